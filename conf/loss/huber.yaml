# Huber loss of the TD error (QT-Opt's choice), kappa = 1.
name: huber                 # element loss: huber, mse
