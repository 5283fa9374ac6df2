# The expert data regime: the environment's built-in controller with a small share of random
# actions (dataset/regime/<env>_expert.yaml). Regimes: random, medium, expert, mixed.
defaults:
  - controller  # the controller source's keys
  - regime@_here_: ${env}_expert  # this env's expert controller and epsilon (conf/dataset/regime/)
  - _self_
