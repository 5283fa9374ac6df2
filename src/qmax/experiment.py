"""The iteration loop of model-based-target Q-learning: the only place that holds state.

``Q_0`` is fitted to the immediate rewards. Then for ``i = 0 .. iterations-1``:

1. ``pi_i = greedy(Q_i)``;
2. ``v_i = V_MB^{pi_i}(s_tp1)`` for every non-terminal next state (Eq. 4);
3. the mode's target ``y_i`` (Eq. 2, 5 or 6) and ``policy_value = mean(r_t + gamma v_i)``;
4. the success rate of ``pi_i`` on the true cart-pole, and the Figure 1 probe targets;
5. ``Q_{i+1}`` fitted to ``y_i`` (skipped after the last iteration: it would not be evaluated).

Every iteration's numbers (all about ``Q_i`` / ``pi_i``) go to ``on_iteration`` together with the
state needed to continue from iteration ``i + 1`` (None after the last iteration), so a caller
can log and checkpoint without this module knowing about MLflow.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from qmax import cartpole, kernels, targets
from qmax.data import Transitions
from qmax.evaluate import EvalResult, evaluate
from qmax.fit import FitResult, fit, split_indices
from qmax.networks import QNetwork, inputs
from qmax.rollout import Model, rollout_values

log = logging.getLogger(__name__)


# -- settings bundles (filled once from the config at the entry point) ---------------------------
@dataclass(frozen=True)
class NetworkSettings:
    hidden: tuple[int, ...]
    activation: str


@dataclass(frozen=True)
class FitSettings:
    lr: float
    betas: tuple[float, float]
    eps: float
    batch_size: int
    patience: int
    max_epochs: int
    val_fraction: float
    warm_start: bool


@dataclass(frozen=True)
class RolloutSettings:
    horizon: int
    gamma: float


@dataclass(frozen=True)
class EvalSettings:
    episodes: int
    steps: int
    seed: int


@dataclass(frozen=True)
class ProbeSettings:
    points: int
    theta_max: float


# -- what each iteration reports ----------------------------------------------------------------
@dataclass(frozen=True)
class IterationResult:
    """Everything measured about ``Q_i`` / ``pi_i`` in iteration ``i``."""

    iteration: int
    metrics: dict[str, float]  # the per-iteration metrics (names as logged)
    q_state: dict[str, torch.Tensor]  # state_dict of Q_i
    probe_targets: torch.Tensor  # (2, P) float64: y_i of (probe state, action a) for a = 0, 1


@dataclass
class LoopState:
    """What continuing at iteration ``next_iteration`` needs (Adam restarts every fit)."""

    next_iteration: int
    q_flat: torch.Tensor  # parameters of Q_{next_iteration}
    fit: FitResult  # the fit that produced them
    fit_seconds: float
    m_data: torch.Tensor | None  # running max m_{i} on the dataset's next states (max mode)
    m_probe: torch.Tensor | None  # running max on the probe's next states (max mode)
    greedy_prev: torch.Tensor | None  # pi_i(s_t) on the dataset, for `greedy_changed`
    generator_state: torch.Tensor = field(repr=False)


def probe_states(points: int, theta_max: float) -> torch.Tensor:
    """Figure 1's probe: ``points`` pole angles evenly in [-theta_max, theta_max], rest 0. (P, 4)."""
    s = torch.zeros(points, 4, dtype=torch.float64)
    s[:, 2] = torch.linspace(-theta_max, theta_max, points, dtype=torch.float64)
    return s


def _probe_transitions(model: Model, probe: torch.Tensor) -> Transitions:
    """Both actions from every probe state, as transitions (2P rows, action 0 first)."""
    s_t = torch.cat((probe, probe))
    a_t = torch.cat(
        (torch.zeros(len(probe), dtype=torch.int64), torch.ones(len(probe), dtype=torch.int64))
    )
    tr = model(s_t, a_t)
    return Transitions(s_t=s_t, a_t=a_t, r_t=tr.r_t, s_tp1=tr.s_tp1, terminal_t=tr.terminal_t)


def greedy_rollout_values(
    model: Model, net: QNetwork, s_0: torch.Tensor, rollout: RolloutSettings, backend: str
) -> torch.Tensor:
    """``V_MB^{greedy(net)}(s_0)`` (Eq. 4), through the compiled kernel where it applies."""
    if backend == "numba" and kernels.applies(net, model):
        return kernels.rollout_values_true(net, s_0, rollout.horizon, rollout.gamma)
    if hasattr(model, "rollout_values"):  # a model with its own rollouts (qmax.learned ensembles)
        return model.rollout_values(net.greedy, s_0, rollout.horizon, rollout.gamma)
    return rollout_values(model, net.greedy, s_0, rollout.horizon, rollout.gamma)


def evaluate_greedy(
    net: QNetwork, start_states: torch.Tensor, steps: int, backend: str
) -> EvalResult:
    """Success rate and mean episode length of ``greedy(net)`` on the true cart-pole."""
    model = cartpole.TrueModel()
    if backend == "numba" and kernels.applies(net, model):
        lengths, success = kernels.episode_lengths_true(net, start_states, steps)
        return EvalResult(
            success_rate=float(success.double().mean()),
            mean_episode_length=float(lengths.double().mean()),
            lengths=lengths,
        )
    return evaluate(net.greedy, model, start_states, steps)


def next_state_values(
    model: Model, net: QNetwork, tr: Transitions, rollout: RolloutSettings, backend: str
) -> torch.Tensor:
    """``v_i = V_MB^{pi_i}(s_tp1)`` on the non-terminal rows, 0 on the terminal ones. (N,)."""
    v = torch.zeros(len(tr), dtype=torch.float64)
    live = ~tr.terminal_t
    v[live] = greedy_rollout_values(model, net, tr.s_tp1[live], rollout, backend)
    return v


def _target(
    mode: str,
    tr: Transitions,
    v: torch.Tensor | None,
    m_prev: torch.Tensor | None,
    net: QNetwork,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The mode's target ``y_i`` for ``tr`` and the new running max (max mode only)."""
    if mode == "baseline":
        return targets.baseline_target(tr.r_t, v, tr.terminal_t, gamma), None
    if mode == "max":
        return targets.max_target(tr.r_t, v, m_prev, tr.terminal_t, gamma)
    if mode == "fqi":
        max_q = net.max_q(tr.s_tp1).double()
        return targets.fqi_target(tr.r_t, max_q, tr.terminal_t, gamma), None
    raise ValueError(f"mode must be one of {targets.MODES}, got {mode!r}")


def run_loop(
    data: Transitions,
    *,
    mode: str,
    model: Model,
    network: NetworkSettings,
    fit_settings: FitSettings,
    rollout: RolloutSettings,
    evaluation: EvalSettings,
    probe: ProbeSettings,
    iterations: int,
    seed: int,
    on_iteration: Callable[[IterationResult, LoopState | None], None] | None = None,
    resume: LoopState | None = None,
    backend: str = "torch",
) -> list[IterationResult]:
    """Run (or continue, from ``resume``) the iterations; returns their results in order.

    ``backend``: ``"torch"`` (plain tensor ops) or ``"numba"`` (compiled kernels for the fit,
    rollouts and evaluation where they apply; see :mod:`qmax.kernels`).
    """
    if mode not in targets.MODES:
        raise ValueError(f"mode must be one of {targets.MODES}, got {mode!r}")
    generator = torch.Generator().manual_seed(seed)
    train_idx, val_idx = split_indices(len(data), fit_settings.val_fraction, generator)
    x = inputs(data.s_t, data.a_t)  # (N, 5) float32
    x_train, x_val = x[train_idx], x[val_idx]
    net = QNetwork(network.hidden, network.activation, generator)
    start_states = cartpole.reset_states(
        evaluation.episodes, torch.Generator().manual_seed(evaluation.seed)
    )
    probe_tr = _probe_transitions(model, probe_states(probe.points, probe.theta_max))
    gamma = rollout.gamma

    def fit_to(y: torch.Tensor) -> tuple[FitResult, float]:
        nonlocal net
        if not fit_settings.warm_start:
            net = QNetwork(network.hidden, network.activation, generator)
        t0 = time.perf_counter()
        y32 = y.to(x.dtype)
        result = fit(
            net, x_train, y32[train_idx], x_val, y32[val_idx],
            lr=fit_settings.lr, betas=fit_settings.betas, eps=fit_settings.eps,
            batch_size=fit_settings.batch_size, patience=fit_settings.patience,
            max_epochs=fit_settings.max_epochs, generator=generator, backend=backend,
        )  # fmt: skip
        return result, time.perf_counter() - t0

    if resume is None:
        fit_result, fit_seconds = fit_to(data.r_t)  # Q_0: the immediate rewards
        m_data = m_probe = greedy_prev = None
        first = 0
    else:
        net.flat.copy_(resume.q_flat)
        generator.set_state(resume.generator_state)
        fit_result, fit_seconds = resume.fit, resume.fit_seconds
        m_data, m_probe, greedy_prev = resume.m_data, resume.m_probe, resume.greedy_prev
        first = resume.next_iteration

    results = []
    for i in range(first, iterations):
        t_start = time.perf_counter()
        t0 = time.perf_counter()
        v = next_state_values(model, net, data, rollout, backend)
        v_probe = (
            None if mode == "fqi" else next_state_values(model, net, probe_tr, rollout, backend)
        )
        t_rollout = time.perf_counter() - t0

        policy_value = float(targets.bootstrap(data.r_t, v, data.terminal_t, gamma).mean())
        y, m_data = _target(mode, data, v, m_data, net, gamma)
        y_probe, m_probe = _target(mode, probe_tr, v_probe, m_probe, net, gamma)

        t0 = time.perf_counter()
        ev = evaluate_greedy(net, start_states, evaluation.steps, backend)
        t_eval = time.perf_counter() - t0

        q = net.q_values(data.s_t)
        greedy = (q[:, 1] > q[:, 0]).long()
        metrics = {
            "target_mean": float(y.mean()),
            "policy_value": policy_value,
            "fit_train_mse": fit_result.train_mse,
            "fit_val_mse": fit_result.val_mse,
            "fit_epochs": float(fit_result.epochs),
            "fit_best_epoch": float(fit_result.best_epoch),
            "success_rate": ev.success_rate,
            "mean_episode_length": ev.mean_episode_length,
            "action_gap_median": float((q[:, 1] - q[:, 0]).abs().median()),
            "time_fit_s": fit_seconds,
            "time_rollout_s": t_rollout,
            "time_eval_s": t_eval,
        }
        if greedy_prev is not None:
            metrics["greedy_changed"] = float((greedy != greedy_prev).double().mean())
        greedy_prev = greedy
        result = IterationResult(
            iteration=i,
            metrics=metrics,
            q_state=net.state_dict(),
            probe_targets=y_probe.view(2, -1).clone(),
        )

        if i + 1 < iterations:
            fit_result, fit_seconds = fit_to(y)  # Q_{i+1}
        metrics["time_iteration_s"] = time.perf_counter() - t_start
        log.info(
            "iter %3d/%d  target_mean %8.3f  policy_value %8.3f  success %.3f  len %7.1f  "
            "val_mse %.4f  epochs %4d  %.1fs",
            i, iterations - 1, metrics["target_mean"], policy_value, ev.success_rate,
            ev.mean_episode_length, metrics["fit_val_mse"], int(metrics["fit_epochs"]),
            metrics["time_iteration_s"],
        )  # fmt: skip
        state = None  # after the last iteration: nothing to continue (Q_{i+1} is not fitted)
        if i + 1 < iterations:
            state = LoopState(
                next_iteration=i + 1,
                q_flat=net.flat.clone(),
                fit=fit_result,
                fit_seconds=fit_seconds,
                m_data=m_data,
                m_probe=m_probe,
                greedy_prev=greedy_prev,
                generator_state=generator.get_state(),
            )
        if on_iteration is not None:
            on_iteration(result, state)
        results.append(result)
    return results
