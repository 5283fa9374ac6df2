# The medium data regime: the built-in controller with so many random actions that episodes
# last a few hundred steps (dataset/regime/<env>_medium.yaml). Regimes: random, medium, expert, mixed.
defaults:
  - controller  # the controller source's keys
  - regime@_here_: ${env}_medium  # this env's medium controller and epsilon (conf/dataset/regime/)
  - _self_
