# Success rate of every greedy policy on the true cart-pole, and the Figure 1 probe.
episodes: 1000  # episodes from CartPole-v1's reset distribution (the same start states every iteration)
steps: 5000  # an episode succeeds when it stays non-terminal for this many steps
seed: 0  # seed of the start states
probe_points: 10000  # Figure 1: pole angles evenly spaced in [-probe_theta_max, probe_theta_max]
probe_theta_max: 0.2095  # rad; the end points lie beyond 12 deg, so their target is r
