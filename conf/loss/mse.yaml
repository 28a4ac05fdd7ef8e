# Squared TD error, 0.5 * d^2.
name: mse                   # element loss: huber, mse, pal
