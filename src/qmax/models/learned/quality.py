"""The learned model's quality: one-step, termination and open-loop K-step errors, logged once
per run, and its per-iteration checks against the equations."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from qmax.data import Transitions
from qmax.envs import Env
from qmax.method import backends
from qmax.method.networks import QNetwork
from qmax.method.rollout import Transition
from qmax.models.equations import EquationsModel
from qmax.models.learned import angles
from qmax.models.learned.ensemble import TerminationClassifier

if TYPE_CHECKING:  # the model's metrics methods call these functions
    from qmax.models.learned.model import LearnedModel

log = logging.getLogger(__name__)


# -- model quality ------------------------------------------------------------------------------
def one_step_errors(model: LearnedModel, data: Transitions) -> dict[str, float]:
    """One-step error of the ensemble mean on ``data`` (e.g. the model's validation part).

    Per state variable ``j``: ``model_val_rmse_j = sqrt(mean((s_hat_tp1,j - s_tp1,j)^2))`` and
    ``model_val_nmse_j = mean(err^2) / var(s_tp1,j - s_t,j)``, the share of the variance of the
    state change that the model does not explain; with a learned reward also ``_r``. A model
    that takes angles as angles (``dynamics.angles=sincos``) wraps both differences.
    """
    tr = model.mean(data.s_t, data.a_t)
    p = model.ens.periodic
    err = angles.difference(tr.s_tp1, data.s_tp1, p)  # (N, d)
    var = angles.wrapped_change(data.s_t, data.s_tp1, p).var(0)
    out = {}
    for j, name in enumerate(model.env.state_names):
        mse = float(err[:, j].square().mean())
        out[f"model_val_rmse_{name}"] = math.sqrt(mse)
        out[f"model_val_nmse_{name}"] = mse / float(var[j])
    if model.reward == "learned":
        r_err = tr.r_t - data.r_t
        out["model_val_rmse_r"] = float(r_err.square().mean().sqrt())
        out["model_val_nmse_r"] = float(r_err.square().mean() / data.r_t.var())
    if model.classifier is not None:
        out.update(termination_errors(model.classifier, data))
    return out


def termination_errors(classifier: TerminationClassifier, data: Transitions) -> dict[str, float]:
    """The classifier on the logged next states ``data.s_tp1`` (e.g. the validation part):
    ``model_val_terminal_accuracy`` (share classified right), ``model_val_terminal_recall``
    (share of the terminal ones found; NaN without any) and ``model_val_terminal_false_rate``
    (share of the non-terminal ones called terminal)."""
    pred, true = classifier(data.s_tp1), data.terminal_t
    pos, neg = int(true.sum()), int((~true).sum())
    return {
        "model_val_terminal_accuracy": float((pred == true).double().mean()),
        "model_val_terminal_recall": float((pred & true).sum()) / pos if pos else math.nan,
        "model_val_terminal_false_rate": float((pred & ~true).sum()) / neg if neg else math.nan,
    }


def open_loop_errors(
    model: Callable[[torch.Tensor, torch.Tensor], Transition],
    env: Env,
    s_0: torch.Tensor,
    horizon: int,
    actions: Callable[[torch.Tensor], torch.Tensor],
    periodic: tuple[int, ...] = (),
) -> tuple[torch.Tensor, float]:
    """Open-loop ``K``-step error of ``model`` against ``env``'s true equations.

    From ``s_0`` (N, d), the true trajectory runs ``s_{k+1} = step(s_k, a_k)`` with
    ``a_k = actions(s_k)`` chosen on the *true* states, and the model runs
    ``s_hat_{k+1} = M(s_hat_k, a_k)`` on the same actions, never corrected. Returns the RMSE per
    state variable of ``s_hat_K - s_K`` (d,) over the rows whose true trajectory stayed
    non-terminal through step ``K - 1`` (a rollout would have stopped the others), and the
    fraction of rows counted. ``periodic``: columns whose difference is wrapped (an angle's
    error of 2 pi is none).
    """
    s_true = s_hat = s_0
    counted = torch.ones(s_0.shape[0], dtype=torch.bool)
    for k in range(horizon):
        a = actions(s_true)
        s_true = env.step(s_true, a)
        s_hat = model(s_hat, a).s_tp1
        if k < horizon - 1:
            counted &= ~env.terminal(s_true)
    err = angles.difference(s_hat, s_true, periodic)[counted]
    rmse = err.square().mean(0).sqrt() if len(err) else torch.full((env.state_dim,), math.nan)
    return rmse, float(counted.double().mean())


def _kstep_metrics(
    prefix: str, rmse: torch.Tensor, counted: float, names: tuple[str, ...]
) -> dict[str, float]:
    out = {f"{prefix}_rmse_{name}": float(rmse[j]) for j, name in enumerate(names)}
    out[f"{prefix}_counted"] = counted
    return out


def quality_metrics(model: LearnedModel, data: Transitions, seed: int) -> dict[str, float]:
    """The once-per-run model metrics: fit report, one-step and random-action K-step errors.

    The start states of the K-step errors are the model's held-out (validation) states; random
    actions come from a generator seeded with ``seed``.
    """
    held_out = data.subset(model.val_idx)
    out = one_step_errors(model, held_out)
    generator = torch.Generator().manual_seed(seed)

    def random_actions(s: torch.Tensor) -> torch.Tensor:
        return torch.randint(model.env.n_actions, (s.shape[0],), generator=generator)

    if model.env.equations:  # the K-step errors need the true equations
        rmse, counted = open_loop_errors(
            model.mean, model.env, held_out.s_t, model.use.error_horizon, random_actions,
            model.ens.periodic,
        )  # fmt: skip
        out.update(_kstep_metrics("model_kstep_random", rmse, counted, model.env.state_names))
    report = model.report
    out.update(
        {
            "model_fit_val_mse": sum(report.val_mse) / len(report.val_mse),
            "model_fit_epochs": float(report.epochs),
            "model_fit_best_epoch": sum(report.best_epoch) / len(report.best_epoch),
            "model_fit_s": report.seconds,
            "model_from_cache": float(model.from_cache),
        }
    )
    return out


def iteration_metrics(
    model: LearnedModel,
    net: QNetwork,
    data: Transitions,
    policy_value: float,
    horizon: int,
    gamma: float,
    backend: str,
) -> dict[str, float]:
    """Per-iteration metrics of a learned-model run about ``pi_i = greedy(net)``.

    ``policy_value_true``: the policy value of ``pi_i`` with rollouts on the true equations (same
    states, horizon and gamma); ``policy_value_gap = policy_value - policy_value_true``; the
    open-loop K-step error of the ensemble mean under the greedy actions of ``pi_i``. Without
    equations (``env=none``) there is nothing to compare with: ``{}``.
    """
    t0 = time.perf_counter()
    env = model.env
    if not env.equations:
        return {}
    true_value = backends.policy_value(EquationsModel(env), net, data, horizon, gamma, backend)
    held_out = data.subset(model.val_idx)
    rmse, counted = open_loop_errors(
        model.mean, env, held_out.s_t, model.use.error_horizon, net.greedy, model.ens.periodic
    )
    out = {
        "policy_value_true": true_value,
        "policy_value_gap": policy_value - true_value,
        **_kstep_metrics("model_kstep_greedy", rmse, counted, env.state_names),
    }
    out["time_model_check_s"] = time.perf_counter() - t0
    return out
