# @package _global_
mode: baseline  # Eq. 5: y_i = r_t + gamma * V_MB^{pi_i}(s_tp1)
