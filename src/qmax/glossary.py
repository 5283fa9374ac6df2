"""Every metric a run logs, with its meaning: the one table the documentation's metric page and
the analysis's column order are generated from (this module imports nothing).

Names are MLflow metric keys, logged with ``step = iteration``; all are about ``Q_i`` / ``pi_i``
unless they say otherwise. A name ending in ``_*`` stands for one metric per state variable
(``_x``, ``_theta``, ...; ``_r`` for a learned reward). :data:`ORDER` is the column order of the
analysis's per-iteration table (names not in it follow alphabetically).
"""

from __future__ import annotations

# name -> (when it is logged, meaning); the order is the table's
METRICS: dict[str, tuple[str, str]] = {
    "target_mean": (
        "always",
        "`mean_t y_i`, the mean fitted target (never decreases in max mode)",
    ),
    "policy_value": (
        "always",
        "`mean_t (r_t + gamma v_i)` (terminal: `r_t`): the rollout value of `pi_i` itself on the "
        "model, an off-policy evaluation on the dataset's states; equals `target_mean` in "
        "baseline mode; in fqi mode `target_mean - policy_value` is the overestimation "
        "bootstrapping builds up. Policy selection picks the iteration with the highest value",
    ),
    "success_rate": (
        "with a simulator (not `eval=none`)",
        "fraction of `eval.episodes` episodes from the environment's reset distribution (seeded, "
        "the same every iteration) that succeed: cart-pole: `pi_i` keeps it non-terminal for "
        "`eval.steps` steps; acrobot, mountain car: `pi_i` reaches the goal within `eval.steps`; "
        "lunar lander: the episode's return in Gymnasium itself (reset seeds `eval.seed`, "
        "`eval.seed + 1`, ..) reaches 200",
    ),
    "mean_return": (
        "where the episodes run in Gymnasium itself (lunar lander)",
        "the evaluation episodes' mean return (Gymnasium's reward)",
    ),
    "mean_episode_length": (
        "with a simulator",
        "mean steps until termination, capped at `eval.steps` (goal tasks: lower is better)",
    ),
    "fit_train_mse": (
        "always",
        "`mean (Q_i(s_t, a_t) - y_{i-1})^2` on the fit's training part (for `Q_0`: against `r_t`)",
    ),
    "fit_val_mse": ("always", "the same on the validation part"),
    "fit_epochs": ("always", "epochs the fit of `Q_i` ran"),
    "fit_best_epoch": (
        "always",
        "the epoch whose parameters the fit kept (0: the starting ones)",
    ),
    "action_gap_median": (
        "always",
        "`median_t (Q_i(s_t, a_(1)) - Q_i(s_t, a_(2)))`, the gap between the two largest "
        "Q-values of a dataset state: how decisive the greedy choice is",
    ),
    "greedy_changed": (
        "from iteration 1",
        "fraction of dataset states whose greedy action differs from `pi_{i-1}`'s",
    ),
    "action_gap_over_rmse": (
        "when `fit_val_mse > 0`",
        "`action_gap_median / sqrt(fit_val_mse)`: the greedy choice's margin against the fit's "
        "error (below 1: the fit's noise can flip it)",
    ),
    "model_survival": (
        "`eval.survival`; by default with `dynamics=learned` or `eval=none`",
        "fraction of the dataset's episode starts from which `pi_i` succeeds on the rollout "
        "model (a learned ensemble: its mean) within `eval.steps` steps: needs only the data and "
        "the model, so it is an offline selection metric",
    ),
    "data_return_active": (
        "with `targets.data_returns=true`",
        "share of the transitions with a logged return whose running max `m_i` is that return "
        "(no rollout of `pi_0 .. pi_i` has exceeded what the data did)",
    ),
    "cloned_policy_value": (
        "with `targets.cloned_policy=true`, at iteration 0",
        "`policy_value` of the policy cloned from the logged actions, whose rollouts joined the "
        "running max",
    ),
    "random_policy_value": (
        "with `targets.random_rollouts=true`, at iteration 0",
        "`policy_value` of uniformly random actions, whose rollouts joined the running max",
    ),
    "model_survival_starts": (
        "with `model_survival` and `eval.survival_starts`",
        "how many of the dataset's episode starts `model_survival` ran from (the first "
        "`eval.survival_starts` of them)",
    ),
    "target_greedy_agreement": (
        "with `targets.actions=all`",
        "fraction of dataset states where `argmax_a Q_i(s_t, a)` equals `argmax_a y_{i-1}(s_t, a)`,"
        " the action the targets `Q_i` was fitted to rank first",
    ),
    "target_mean_logged": (
        "with `targets.actions=all`",
        "the mean target of the logged actions (`target_mean` is then over every action's)",
    ),
    "policy_target_agreement": (
        "with `policy.distill=true`",
        "fraction of dataset states where the acting policy `pi_i` (the distilled classifier "
        "`C_i`; with `policy.actor=true` the candidate nearest to the actor's index) picks "
        "`argmax_a y_{i-1}(s_t, a)`, the best action of the targets it was fitted to "
        "(`target_greedy_agreement` is then `Q_i`'s)",
    ),
    "distill_train_loss": (
        "with `policy.distill=true`",
        "the classifier `C_i`'s cross-entropy `mean_t (logsumexp_a C_i(s_t, a) - "
        "C_i(s_t, argmax_a y_{i-1}(s_t, a)))` on the fit's training states (nats)",
    ),
    "distill_val_loss": ("the same", "the same on the validation states"),
    "distill_epochs": ("the same", "epochs the classifier's fit ran"),
    "distill_best_epoch": ("the same", "the epoch whose parameters it kept (0: the starting ones)"),
    "actor_train_mse": (
        "with `policy.actor=true`",
        "the actor `u_i`'s squared error `mean_t (u_i(s_t) - argmax_a C_i(s_t, a))^2` against the "
        "classifier's choices on the fit's training states (candidate indices squared)",
    ),
    "actor_val_mse": ("the same", "the same on the validation states"),
    "actor_epochs": ("the same", "epochs the actor's fit ran"),
    "actor_best_epoch": ("the same", "the epoch whose parameters it kept (0: the starting ones)"),
    "acting_changed": (
        "with `policy.acting_states`, every iteration but the last",
        "share of the states where `pi_i` acts whose one-step improvement's candidate is not "
        "`pi_i`'s own (0: `pi_i` is greedy on its own values there); they join `C_{i+1}`'s fit",
    ),
    "policy_value_select": (
        "with `eval.select_horizon` set",
        "`mean_s V_MB^{pi_i}(s)` at horizon `eval.select_horizon` and discount "
        "`eval.select_gamma` (default `rollout.gamma`) over the dataset's episode "
        "starts (the logged resets): an offline selection metric that can look as far ahead as "
        "the success criterion (`analyze.py --select-by policy_value_select`)",
    ),
    "fit_val_cql_gap": (
        "with `fqi.cql_alpha > 0`",
        "`mean_t (logsumexp_a Q_i(s_t, a) - Q_i(s_t, a_t))` on the validation part",
    ),
    "policy_value_true": (
        "with `dynamics=learned` and a named environment",
        "`policy_value` of `pi_i` with the rollouts on the environment's true equations",
    ),
    "policy_value_gap": (
        "with `policy_value_true`",
        "`policy_value - policy_value_true`: the learned model's optimism about `pi_i`",
    ),
    "model_kstep_greedy_rmse_*": (
        "with `policy_value_true`",
        "open-loop `dynamics.error_horizon`-step error of the ensemble mean against the true "
        "equations under `pi_i`'s actions, from the model's held-out states, per state variable",
    ),
    "model_kstep_greedy_counted": (
        "with `policy_value_true`",
        "share of those start states whose true trajectory did not terminate early",
    ),
    "model_val_rmse_*": (
        "`dynamics=learned`, once (step 0)",
        "the model's one-step RMSE on its held-out part, per state variable",
    ),
    "model_val_nmse_*": (
        "`dynamics=learned`, once",
        "the one-step squared error over the variance of the state change, per state variable",
    ),
    "model_val_terminal_accuracy": (
        "`dynamics.termination=learned`, once",
        "the termination classifier on the held-out logged next states: share right",
    ),
    "model_val_terminal_recall": ("the same", "share of the terminal next states found"),
    "model_val_terminal_false_rate": (
        "the same",
        "share of the non-terminal next states called terminal",
    ),
    "model_kstep_random_rmse_*": (
        "`dynamics=learned` with a named environment, once",
        "open-loop K-step error of the ensemble mean under random actions, per state variable",
    ),
    "model_kstep_random_counted": (
        "the same",
        "share of those start states whose true trajectory did not terminate early",
    ),
    "model_fit_val_mse": (
        "`dynamics=learned`, once",
        "the members' mean validation MSE (standardised outputs)",
    ),
    "model_fit_epochs": ("the same", "epochs the ensemble's fit ran"),
    "model_fit_best_epoch": ("the same", "the members' mean best epoch"),
    "model_fit_s": (
        "the same",
        "wall seconds of the ensemble's fit (a cached ensemble: the time its fit took)",
    ),
    "model_from_cache": ("the same", "1 when the fitted ensemble came from the cache"),
    "time_fit_s": ("always", "wall seconds of the fit that produced `Q_i`"),
    "time_rollout_s": ("always", "wall seconds of iteration `i`'s rollouts (data and probe)"),
    "time_eval_s": ("with a simulator", "wall seconds of the evaluation"),
    "time_train_s": (
        "a peer's run (`src/peers.py score`)",
        "a peer's training wall seconds up to this checkpoint (its runs log `step` = gradient "
        "steps; their `success_rate` and `mean_episode_length` are the same evaluation's)",
    ),
    "time_survival_s": ("with `model_survival`", "wall seconds of `model_survival`"),
    "time_distill_s": ("with `policy.distill=true`", "wall seconds of the classifier's fit"),
    "time_acting_s": (
        "with `policy.acting_states`",
        "wall seconds of the acting states' walk and labels",
    ),
    "time_select_s": ("with `policy_value_select`", "wall seconds of `policy_value_select`"),
    "time_iteration_s": ("always", "wall seconds of the whole iteration"),
    "time_model_check_s": ("with `policy_value_true`", "wall seconds of the learned-model checks"),
}

ORDER = tuple(name for name in METRICS if not name.endswith("*"))


def known(name: str) -> bool:
    """Whether ``name`` is in the glossary (directly or through a ``_*`` pattern)."""
    if name in METRICS:
        return True
    return any(p.endswith("*") and name.startswith(p[:-1]) for p in METRICS)
