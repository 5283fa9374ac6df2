# qmax: one Hydra job = one experiment = one MLflow run.
# Defaults: the paper's cart-pole experiment in max mode. Every value lives once, here in conf/;
# the schema (src/qmax/config.py) gives the types, and the ranges are checked before any work.
defaults:
  - qmax_schema  # the structured schema, registered by src/main.py
  - mode: max  # target mode: baseline (Eq. 5), max (Eq. 6), fqi (Eq. 2)
  - dynamics: equations  # rollout model: equations (the environment's true equations) or learned
  - network: mlp  # Q-network architecture
  - optimizer: adam  # optimizer of every fit
  - fit: early_stopping  # regression of Q on the targets
  - rollout: model_based  # horizon K and discount gamma of the rollout targets
  - eval: paper  # success-rate evaluation and the Figure 1 probe
  - dataset: random_policy  # the offline dataset
  - tracking: local  # where MLflow runs go
  - env: cartpole  # the environment (after rollout/eval: it sets their environment-specific values)
  - _self_
  - experiment: paper  # bundle of values that differ from the above (paper: none; smoke: tiny)

seed: 0  # run seed: train/validation split, network initialisation, mini-batch order
iterations: 100  # Q-iterations; policies pi_0 .. pi_{iterations-1} are evaluated
resume: auto  # auto: skip a FINISHED run of the same config, continue an interrupted one; never: always a new run
backend: numba  # numba: compiled kernels for the fit, rollouts and evaluation of a 1-hidden-layer network on the environment's equations (torch elsewhere); torch: plain tensor ops throughout
threads: 1  # torch intra-op threads per job (1: the tiny network gains nothing from more; run jobs in parallel instead)
