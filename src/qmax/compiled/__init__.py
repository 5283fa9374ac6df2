"""The compiled path, hashed into the run identity: numba kernels generated as source for each
network shape and environment (``kernels``: the fit's epochs, the rollouts and episodes on the
equations) and for a learned ensemble (``learned``). :mod:`qmax.method.backends` chooses when."""
