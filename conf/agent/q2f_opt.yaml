# Q2F-Opt (Bodnar et al. 2020): QT-Opt with an IQN critic: taus ~ U[0, 1], cosine embedding (n = 64)
# multiplied into the state-action features of the last hidden layer (embedding_layer). The CEM scores
# actions with num_scoring_taus fixed midpoint fractions (distorted by the risk measure): a deterministic
# quadrature of E Z(beta(tau)). With the embedding at the last layer that score folds into one head
# vector and costs what QT-Opt's costs; embedding_layer=first makes the CEM K times dearer.
# The chosen action's target distribution uses N' = 32 sampled fractions.
name: q2f_opt               # agent name used in run directories and plots
critic: iqn                 # critic head: mlp, qr, iqn
hidden_sizes: [256, 256]    # hidden layer widths of the critic
embedding_layer: last       # hidden layer the tau embedding multiplies: last (cheap scoring) or first
num_cosines: 64             # n of the cosine embedding (IQN: 64)
num_taus: 32                # N sampled fractions of the online prediction in the loss (Q2-Opt: 32)
num_target_taus: 32         # N' sampled fractions of the target distribution (Q2-Opt: 32)
num_scoring_taus: 32        # K midpoint fractions of the CEM's score (Q2-Opt: K = 32, sampled)
risk: neutral               # score distortion: neutral (the paper), cvar, wang, cpw, pow
risk_eta: 0.0               # the distortion's parameter (e.g. cvar 0.25, wang -0.75, cpw 0.71)
