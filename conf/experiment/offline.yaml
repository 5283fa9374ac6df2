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
  actions: all
  data_returns: true
policy:
  distill: true
eval:
  select_gamma: 1.0
