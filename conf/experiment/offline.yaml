# @package _global_
# The recommended setting for a controller from logged data alone, the same on every problem:
# the learned model (angles as angles where the problem has them), max mode with a target for
# every action, the distilled policy acting, the data's own returns in the running max, and the
# selection on undiscounted model returns. Chosen on screens of cart-pole and acrobot (the
# generality study); not the paper's experiment (experiment=paper).
defaults:
  - override /mode: max
  - override /dynamics: learned
iterations: 30  # the offline studies' length: the selected and final iterations settle well before
dynamics:
  angles: sincos  # no effect where the problem has no periodic variable
targets:
  actions: all  # a target for every action of every dataset state
  data_returns: true  # the data's own returns join the running max as lower bounds
policy:
  distill: true  # the acting policy follows the targets' best action
eval:
  select_gamma: 1.0  # undiscounted model returns where a selection looks past the horizon
