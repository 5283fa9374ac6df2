# Model-based rollout targets (Eq. 4): V_MB(s) = sum_{k<K} gamma^k R(s_k, pi(s_k), s_{k+1}).
horizon: 500  # K, rollout steps (the paper does not state it)
gamma: 0.99  # discount, in (0, 1] (the paper does not state it)
