# No simulator: no success rate. What is logged needs only the data and the rollout model:
# policy_value, model_survival (the greedy policy on the model from the data's episode starts),
# the fit errors, the diagnostics and the Figure 1 probe.
simulator: false
episodes: null  # unused (no simulator episodes)
steps: 5000  # model_survival: an episode start succeeds when the policy keeps going this many steps on the model (goal tasks: reaches the goal within them)
seed: null  # unused
probe_points: 10000  # Figure 1: states along the env's probe variable
probe_all: false  # false: baseline mode computes the probe's targets (2 x probe_points rollouts) only at the 4 iterations Figure 1 draws by default (max mode needs every iteration for its running max; fqi's cost nothing); true: at every iteration
survival: null  # model_survival (the greedy policy on the rollout model from the data's episode starts, 5000 steps): null: only with dynamics=learned or without a simulator (under the true equations it is this evaluation again from other starts, and costs as much); true / false: always / never
probe_every: null  # the probe's schedule: null: as above (probe_all, the mode's needs); k: iterations 0, k, 2k, .. and the last, in every mode (max mode's probe then keeps its running max over those iterations only; the data's running max, the fit and every selection are untouched); 0: no probe (no Figure 1)
survival_every: null  # model_survival's schedule: null: every iteration; k: iterations 0, k, 2k, .. and the last (a selection by model_survival then picks among those)
survival_starts: null  # model_survival from the first this many of the data's episode starts (null: all; the count is logged as model_survival_starts); policy_value_select keeps every start
select_horizon: null  # policy_value_select: the mean rollout value of pi_i from the data's episode starts at this horizon (e.g. eval.steps, so the selection looks as far as success does; analyze.py --select-by policy_value_select); null: not logged (policy_value's rollout horizon is the selection's)
select_gamma: null  # policy_value_select's discount; null: rollout.gamma (0.99: the steps after ~500 weigh < 1 %, so a longer horizon barely changes the value; 1.0: the undiscounted reward until failure, which ranks how long a policy lasts)
