# @package _global_
mode: fqi  # Eq. 2: y_i = r_t + gamma * max_a Q_i(s_tp1, a), the bootstrapped (NFQ-style) reference
