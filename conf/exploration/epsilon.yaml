# Epsilon-greedy around the CEM policy: a uniform random action with probability epsilon.
name: epsilon               # exploration: epsilon
epsilon: 0.02               # probability of a uniform random action (paper's vanilla setting: 0.02)
