# No simulator: no success rate. What is logged needs only the data and the rollout model:
# policy_value, model_survival (the greedy policy on the model from the data's episode starts),
# the fit errors, the diagnostics and the Figure 1 probe.
simulator: false
episodes: null  # unused (no simulator episodes)
steps: 5000  # model_survival: an episode start succeeds when the policy keeps going this many steps on the model (goal tasks: reaches the goal within them)
seed: null  # unused
probe_points: 10000  # Figure 1: states along the env's probe variable
