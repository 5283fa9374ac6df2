# @package _global_
# The paper's cart-pole experiment: the defaults of every group are its settings.
