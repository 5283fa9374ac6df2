# The mixed data regime: the first half of the transitions from the random policy, the second
# from the expert regime's controller (dataset/regime/<env>_mixed.yaml). Regimes: random,
# medium, expert, mixed.
defaults:
  - controller  # the controller source's keys
  - regime@_here_: ${env}_mixed  # this env's mixed controller and epsilon (conf/dataset/regime/)
  - _self_
