# Transition model M (and optionally reward R) learned from the offline dataset alone: an ensemble
# of MLPs predicting the state change s_tp1 - s_t from [s_t, a_t], inputs and outputs standardised
# on the model's training part; fitted once per run before the Q-iterations and cached on disk
# (beside the dataset, keyed by the dataset's contents and the settings from `seed` to `reward`).
name: learned  # which transition model the rollouts use
seed: 0  # model seed (split, init, mini-batch order); separate from the run seed, so a seed sweep fits one model
members: 5  # ensemble size E
hidden: [64, 64]  # hidden layer sizes of every member: 4+1 -> 64 -> 64 -> 4
activation: silu  # relu | tanh | silu (smooth dynamics: silu fits ~5x better than relu at equal epochs)
lr: 0.001  # Adam learning rate
batch_size: 256  # mini-batch size
max_epochs: 500  # epoch cap of the fit
patience: 20  # a member stops when its validation MSE has not improved for this many epochs
val_fraction: 0.2  # the model's own validation share (held-out states of the error metrics too)
# known: the named env's reward formula on the predicted s_tp1 (the reward is a
# stated function of the state, so only M is learned); learned: the ensemble also predicts r_t
# (a fifth output).
reward: known
# reward=learned: the predicted reward clipped to the range of the data's rewards [min r_t, max r_t]
# (the usual model-based practice: the model cannot promise rewards the data never showed, and the
# data's maximum is then a bound of every reward, which max mode's early stop of rollouts needs).
reward_clip: true
# known: the named env's termination bounds on the predicted s_tp1; learned: a classifier
# p(terminal | s_tp1) (an MLP of the members' hidden sizes, fitted on the logged terminal_t).
termination: known
members_use: mean  # next state in rollouts: mean (ensemble mean) | random_step (random member per step) | random_rollout (one random member per rollout row); draws use the run seed
# none: plain rollouts; penalty: every reward is r - penalty * u, u = mean over the 4 state
# variables of the members' std of the standardised predicted state change; min_members: the
# value of a rollout is the minimum over the E members' own rollouts (members_use unused then).
pessimism: none
penalty: 1.0  # c of pessimism=penalty (u is in standard deviations of the data's state change)
error_horizon: 20  # K of the open-loop K-step model error metrics (random and greedy actions)
# the environment's angles (acrobot's theta1, theta2: wrapped into [-pi, pi]): null (raw): real
# numbers, the change regressed as it is (a crossing of +-pi is a jump of 2 pi); sincos: each
# angle enters as (sin, cos), the model predicts its wrapped change and wraps the next state,
# and the error metrics wrap the difference. No effect where the env has no periodic variable.
angles: null
weight_decay: null  # L2 on the members' weights, w * W added to each weight's gradient (mbrl-lib: 5e-5); null: none
elites: null  # keep the members of lowest held-out MSE (mbrl-lib, MBPO: 5 of 7); null: every member
# gaussian_nll: probabilistic members (mbrl-lib, PETS, MBPO): each predicts a mean and a
# log-variance (soft-bounded to [-10, 0.5]) per output, fitted by the Gaussian negative
# log-likelihood, stopped and ranked by the held-out MSE of the mean; rollouts use the means.
# null: mse (deterministic members)
loss: null
