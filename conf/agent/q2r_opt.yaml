# Q2R-Opt (Bodnar et al. 2020): QT-Opt with a QR-DQN critic, N fixed quantiles at tau_i = (2i+1)/(2N).
# The CEM scores actions by the (risk-weighted) mean of the quantiles. Combines with replay=per,
# exploration=noisy and loss=pal (quantile PAL, the paper's Eq. 3).
name: q2r_opt               # agent name used in run directories and plots
critic: qr                  # critic head: mlp, qr, iqn
hidden_sizes: [256, 256]    # hidden layer widths of the critic
num_quantiles: 100          # N fixed quantiles (Q2-Opt: 100)
risk: neutral               # score distortion: neutral (the paper), cvar, wang, cpw, pow
risk_eta: 0.0               # the distortion's parameter (e.g. cvar 0.25, wang -0.75, cpw 0.71)
