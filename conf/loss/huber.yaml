# Huber loss of the TD error (QT-Opt's choice), kappa = 1.
name: huber                 # element loss: huber, mse, pal
kappa: 1.0                  # Huber threshold between the quadratic and the linear branch
