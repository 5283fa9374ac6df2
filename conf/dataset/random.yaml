# The random data regime: the paper's dataset, exactly dataset=random_policy (the same config,
# so the same run key). Regimes: random, medium, expert, mixed (docs/own-data.md).
defaults:
  - random_policy  # nothing else: the paper's dataset
  - _self_
