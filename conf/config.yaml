# qmax: one Hydra job = one experiment = one MLflow run.
# Defaults: the paper's cart-pole experiment in max mode. Every value lives once, here in conf/;
# the schema (src/qmax/experiment/config.py) gives the types, and the ranges are checked before any work.
defaults:
  - qmax_schema  # the structured schema, registered by src/main.py
  - mode: max  # target mode: baseline (Eq. 5), max (Eq. 6), fqi (Eq. 2)
  - dynamics: equations  # rollout model: equations (the environment's true equations) or learned
  - network: mlp  # Q-network architecture
  - optimizer: adam  # optimizer of every fit
  - fit: early_stopping  # regression of Q on the targets
  - rollout: model_based  # horizon K and discount gamma of the rollout targets
  - eval: paper  # success-rate evaluation and the Figure 1 probe
  - dataset: random_policy  # the offline dataset
  - tracking: local  # where MLflow runs go
  - env: cartpole  # the environment (after rollout/eval: it sets their environment-specific values)
  - _self_
  - experiment: paper  # bundle of values that differ from the above (paper: none; smoke: tiny)
  - override hydra/launcher: joblib  # -m sweeps run their jobs in parallel on all local cores (hydra/launcher=basic: one after another)

seed: 0  # run seed: train/validation split, network initialisation, mini-batch order
iterations: 100  # Q-iterations; policies pi_0 .. pi_{iterations-1} are evaluated
resume: auto  # auto: skip a FINISHED run of the same config, continue an interrupted one, refuse one RUNNING under another launch's live lease; wait: as auto, but wait for that launch to end; never: always a new run
backend: numba  # numba: compiled kernels for the fit, rollouts and evaluation of a 1-hidden-layer network on the environment's equations (torch elsewhere); torch: plain tensor ops throughout
targets:
  max: pointwise  # mode=max only: how the iterations' rollout values v_j combine into m_i (y_i = r + gamma m_i). pointwise: m_i = max_{j<=i} v_j (Eq. 6, the paper); best_policy: m_i = v_b of the best policy so far by policy_value (b = argmax_{j<=i}, ties to the earliest); window: m_i = max of v_j over the last targets.window iterations; decayed: m_i = v_i + targets.decay * max(m_{i-1} - v_i, 0)
  window: 10  # targets.max=window: iterations the point-wise max looks back over (n >= iterations: the paper's max)
  decay: 0.8  # targets.max=decayed: the share of the running max's excess over v_i kept per iteration (0: baseline targets; the excess halves every log(0.5)/log(decay) iterations)
  data_returns: null  # mode=max, targets.max=pointwise: true: the data's own K-step returns after each s_tp1 (the logged episode's rewards; where it was cut by a time limit or the data's end, the unseen steps at min(r_min, 0) each) join the running max as one more lower bound from iteration 0 (a realised return is at most the optimal value in a deterministic problem; on a learned model it bounds the true value, not the model's); null: false (the paper)
  cloned_policy: null  # mode=max, targets.max=pointwise: true: a policy cloned from the logged actions (a classifier of Q's shape fitted to a_t on the fit's split, its own seeded stream) is rolled out once from every fitted row's s_tp1, and those values join the running max from iteration 0 (any policy's rollout value is a lower bound of the optimal one on the model; on an expert's data it is the expert's); null: false
  random_rollouts: null  # mode=max, targets.max=pointwise: true: from every fitted row's s_tp1, one rollout of uniformly random actions (a candidate drawn at every step from its own seeded stream) on the model, whose values join the running max from iteration 0 (an achieved return is a lower bound of the optimal value on a deterministic model: a way out of a greedy fixed point where the first greedy policy never reaches a sparse goal); null: false
  actions: data  # data: one target per logged transition (the paper); all: a target for every action of every dataset state, the other actions' next states from the model (DESIGN 6.1; A x the rollouts)
fqi:  # remedies of the bootstrapped targets (mode=fqi only; these values are plain fqi). Q^- bootstraps.
  double: false  # clipped double Q: two networks Q^A, Q^B (own init, same split, both fitted to y); y = r + gamma min_k Q^-_k(s', argmax_a Q^-_A(s', a)); pi = greedy(Q^A)
  clip: false  # clip non-terminal targets to [min(r_min, 0) / (1 - gamma), max(r_max, 0) / (1 - gamma)] from the dataset's rewards (0: termination is absorbing)
  target_every: 1  # Q^- (a target network) is refreshed to Q_i every this many iterations (1: Q^- = Q_i, plain fqi)
  cql_alpha: 0.0  # discrete CQL: the fit's loss adds alpha * mean_t (logsumexp_a Q(s_t, a) - Q(s_t, a_t)) (torch path)
  running_max: false  # point-wise max of the bootstrapped targets over the iterations: y_i = max(y_{i-1}, y)
policy:  # the acting policy pi_i: its rollouts, evaluation and checkpoints
  distill: false  # false: pi_i = greedy(Q_i) (the paper); true: a classifier of Q's shape (its outputs as logits), fitted by cross-entropy to argmax_a y_{i-1}(s, a) on the fit's split (needs targets.actions=all; rollouts and evaluation through the same kernels: pi_i = argmax of its outputs)
  patience: 10  # policy.distill=true: the classifier's early stopping on the validation cross-entropy (batch size, Adam and epoch cap: the fit's)
  actor: null  # policy.distill=true on a continuous action (pendulum, mountaincar_continuous; either dynamics): true: a deterministic actor u(s) = (G-1)/2 (1 + tanh f(s)) acts, a real candidate index regressed (MSE) onto the classifier's choices argmax_a C_i(s, a), acting between the candidates (rollouts compiled; the evaluation on torch); null: false
  acting_states: null  # policy.distill=true: M (an integer): each iteration, M states where pi_i acts (the state after k ~ U[0, K) of its steps from M dataset states on the model's point prediction, the same draws every iteration) join the distilled policy's (and the actor's) training part, labelled with pi_i's one-step improvement argmax_a [R(s, a, s') + gamma V_MB^{pi_i}(s')], s' the point prediction; null: none (the dataset's states only)
variant: null  # a study's name for this run's settings (param and tag `variant`; analyse with --group-by variant)
threads: 1  # torch intra-op threads per job (1: the tiny network gains nothing from more; run jobs in parallel instead)
hydra:
  callbacks:
    sweep_summary:  # a sweep ends with a table of its runs, the MLflow UI's address and the analysis command
      _target_: qmax.analysis.sweep_table.SweepSummary  # reads the store, never fails a sweep
    slurm_requeue:  # submitit launchers: a job Slurm requeues after a node failure is waited for, not counted failed
      _target_: qmax.experiment.requeue.RequeueAware  # an ended state but COMPLETED is final only after 2 minutes of polls
