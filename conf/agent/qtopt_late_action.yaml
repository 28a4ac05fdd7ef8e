# QT-Opt with DDPG's critic (Lillicrap et al. 2016): the action enters the second hidden layer, so the state's
# first layer runs once per state and each candidate action of the max costs one layer's action half and the head
# (about 60x fewer multiply-adds than QT-Opt's critic for Reacher's 2-D actions; the same layers and update cost).
name: qtopt_late_action     # agent name used in run directories and plots
critic: late_action         # critic head: the action head over a state trunk (qtopt_torchrl/modules/critic.py)
hidden_sizes: [256, 256]    # hidden layer widths of the critic, the trunk's first
action_layer: 1             # the hidden layer the action enters (0 would be QT-Opt's critic: agent=qtopt)
