# PAL (Fujimoto et al. 2020): the loss whose uniform-sampling gradient equals prioritized replay's
# (LAP) in expectation; the paper's alternative to PER. Refused together with replay=per.
name: pal                   # element loss: huber, mse, pal
alpha: 0.4                  # PAL exponent (Fujimoto et al.: 0.4; the paper used 0.5: loss.alpha=0.5)
kappa: 1.0                  # threshold between the quadratic and the power branch (paper's Eq. 3: 1)
