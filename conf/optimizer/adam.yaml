# Adam, as torch.optim.Adam; its state starts fresh at every fit.
lr: 0.01  # learning rate
betas: [0.9, 0.999]  # decay rates of the first and second moment estimates
eps: 1.0e-8  # added to the denominator
