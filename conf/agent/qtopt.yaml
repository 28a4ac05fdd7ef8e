# Vanilla QT-Opt (Kalashnikov et al. 2018): a scalar MLP critic Q(s, a), maximised by CEM.
name: qtopt                 # agent name used in run directories and plots
critic: mlp                 # critic head: mlp (scalar state_action_value)
hidden_sizes: [256, 256]    # hidden layer widths of the critic
