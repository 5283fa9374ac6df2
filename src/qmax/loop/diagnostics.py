"""The per-iteration metrics of ``Q_i`` / ``pi_i``: one function that names and computes them all.

Every name is explained in :data:`qmax.glossary.METRICS` (the docs' metric table and the
analysis's column order come from there; a test checks that every logged name is in it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from qmax.method.distill import DistillResult
from qmax.method.evaluate import EvalResult
from qmax.method.fit import FitResult
from qmax.method.networks import action_gap, greedy_actions


@dataclass(frozen=True)
class AllActionTargets:
    """With ``targets.actions=all``: this iteration's targets of every row, the logged rows,
    and the targets ``Q_i`` was fitted to (``y_{i-1}``; ``r`` for ``Q_0``)."""

    y: torch.Tensor  # (A N,) action-major
    logged: torch.Tensor  # (N,)
    y_prev: torch.Tensor  # (A N,)
    n_actions: int


def iteration_metrics(
    *,
    y: torch.Tensor,
    policy_value: float,
    fit: FitResult,
    fit_seconds: float,
    rollout_seconds: float,
    q: torch.Tensor,
    greedy_prev: torch.Tensor | None,
    evaluation: EvalResult | None,
    eval_seconds: float,
    survival: float | None,
    survival_seconds: float,
    all_actions: AllActionTargets | None,
    acting: torch.Tensor | None = None,
    distilled: DistillResult | None = None,
    distill_seconds: float = 0.0,
    actor_fit: DistillResult | None = None,
    select_value: float | None = None,
    select_seconds: float = 0.0,
) -> tuple[dict[str, float], torch.Tensor]:
    """The iteration's metrics (names as logged) and ``pi_i``'s actions on the dataset.

    ``q``: ``Q_i(s_t, .)`` on the dataset's states (N, A); ``acting``: the acting policy's
    actions there when it is not ``greedy(q)`` (a distilled classifier's, whose fit is
    ``distilled``; an actor's nearest candidates, its fit ``actor_fit``); ``greedy_prev``:
    ``pi_{i-1}``'s actions there (None at iteration 0);
    ``evaluation``: the simulator's (None without one); ``survival``: ``model_survival`` where it
    is logged; ``select_value``: ``policy_value_select`` where it is logged."""
    greedy = greedy_actions(q)
    pi = greedy if acting is None else acting
    metrics = {
        "target_mean": float(y.mean()),
        "policy_value": policy_value,
        "fit_train_mse": fit.train_mse,
        "fit_val_mse": fit.val_mse,
        "fit_epochs": float(fit.epochs),
        "fit_best_epoch": float(fit.best_epoch),
        "action_gap_median": float(action_gap(q).median()),
        "time_fit_s": fit_seconds,
        "time_rollout_s": rollout_seconds,
    }
    if survival is not None:
        metrics["model_survival"] = survival
        metrics["time_survival_s"] = survival_seconds
    if evaluation is not None:
        metrics["success_rate"] = evaluation.success_rate
        metrics["mean_episode_length"] = evaluation.mean_episode_length
        if evaluation.mean_return is not None:  # run in Gymnasium itself
            metrics["mean_return"] = evaluation.mean_return
        metrics["time_eval_s"] = eval_seconds
    if all_actions is not None:
        aa = all_actions
        metrics["target_mean_logged"] = float(aa.y[aa.logged].mean())
        # does pi_i = greedy(Q_i) pick the action its own targets y_{i-1} rank first?
        y_best = greedy_actions(aa.y_prev.view(aa.n_actions, -1).T)  # (N,)
        metrics["target_greedy_agreement"] = float((greedy == y_best).double().mean())
        if acting is not None:  # does the acting policy pick that action?
            metrics["policy_target_agreement"] = float((acting == y_best).double().mean())
    if distilled is not None:
        metrics["distill_train_loss"] = distilled.train_loss
        metrics["distill_val_loss"] = distilled.val_loss
        metrics["distill_epochs"] = float(distilled.epochs)
        metrics["distill_best_epoch"] = float(distilled.best_epoch)
        metrics["time_distill_s"] = distill_seconds
    if actor_fit is not None:  # policy.actor: its squared error in candidate indices squared
        metrics["actor_train_mse"] = actor_fit.train_loss
        metrics["actor_val_mse"] = actor_fit.val_loss
        metrics["actor_epochs"] = float(actor_fit.epochs)
        metrics["actor_best_epoch"] = float(actor_fit.best_epoch)
    if select_value is not None:
        metrics["policy_value_select"] = select_value
        metrics["time_select_s"] = select_seconds
    if fit.val_mse > 0:
        metrics["action_gap_over_rmse"] = metrics["action_gap_median"] / math.sqrt(fit.val_mse)
    if fit.val_cql_gap is not None:
        metrics["fit_val_cql_gap"] = fit.val_cql_gap
    if greedy_prev is not None:
        metrics["greedy_changed"] = float((pi != greedy_prev).double().mean())
    return metrics, pi


def summary_line(i: int, iterations: int, metrics: dict[str, float]) -> str:
    """The log line of one iteration."""
    if "success_rate" in metrics:
        evaluated = (
            f"success {metrics['success_rate']:.3f}  len {metrics['mean_episode_length']:7.1f}"
        )
    elif "model_survival" in metrics:
        evaluated = f"model_survival {metrics['model_survival']:.3f}"
    else:
        evaluated = "no evaluation"
    return (
        f"iter {i:3d}/{iterations - 1}  target_mean {metrics['target_mean']:8.3f}  "
        f"policy_value {metrics['policy_value']:8.3f}  {evaluated}  "
        f"val_mse {metrics['fit_val_mse']:.4f}  epochs {int(metrics['fit_epochs']):4d}  "
        f"{metrics['time_iteration_s']:.1f}s"
    )
