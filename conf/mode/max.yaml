# @package _global_
mode: max  # Eq. 6: y_i = r_t + gamma * max(m_{i-1}, V_MB^{pi_i}(s_tp1)), point-wise running max
