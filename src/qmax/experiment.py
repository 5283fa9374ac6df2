"""The iteration loop of model-based-target Q-learning: the only place that holds state.

``Q_0`` is fitted to the immediate rewards. Then for ``i = 0 .. iterations-1``:

1. ``pi_i = greedy(Q_i)``;
2. ``v_i = V_MB^{pi_i}(s_tp1)`` for every non-terminal next state (Eq. 4);
3. the mode's target ``y_i`` (Eq. 2, 5 or 6) and ``policy_value = mean(r_t + gamma v_i)``;
4. the success rate of ``pi_i`` on the environment's equations (unless ``eval=none``: no
   simulator), the Figure 1 probe targets, and the diagnostics: ``model_survival`` (success from
   the dataset's episode starts on the rollout model, an offline metric; by default only with a
   learned model or without a simulator, :func:`survival_logged`) and ``action_gap_over_rmse``
   (the median action gap over the fit's validation RMSE);
5. ``Q_{i+1}`` fitted to ``y_i`` (skipped after the last iteration: it would not be evaluated).

Every iteration's numbers (all about ``Q_i`` / ``pi_i``) go to ``on_iteration`` together with the
state needed to continue from iteration ``i + 1`` (None after the last iteration), so a caller
can log and checkpoint without this module knowing about MLflow. The loop gets the typed config
(:class:`qmax.config.QmaxConfig`) and the environment; it never names a particular one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch

from qmax import kernels, targets
from qmax.data import Transitions, episode_starts
from qmax.envs import Env, EquationsModel
from qmax.evaluate import EvalResult, episode_lengths, summarise
from qmax.fit import FitResult, fit, split_indices
from qmax.networks import Normalizer, QNetwork, action_gap, average, greedy_actions, inputs
from qmax.rollout import Model, rollout_values

if TYPE_CHECKING:
    from qmax.config import QmaxConfig, RolloutConfig

log = logging.getLogger(__name__)


# -- what each iteration reports ----------------------------------------------------------------
@dataclass(frozen=True)
class IterationResult:
    """Everything measured about ``Q_i`` / ``pi_i`` in iteration ``i``."""

    iteration: int
    metrics: dict[str, float]  # the per-iteration metrics (names as logged)
    q_state: dict[str, torch.Tensor]  # state_dict of Q_i
    probe_targets: torch.Tensor | None  # (A, P) float64: y_i of (probe state, action a); None
    # where the probe was not computed (baseline mode outside probe_iterations, eval.probe_all=false)


@dataclass
class LoopState:
    """What continuing at iteration ``next_iteration`` needs (Adam restarts every fit)."""

    next_iteration: int
    q_flat: torch.Tensor  # parameters of Q_{next_iteration}
    fit: FitResult  # the fit that produced them
    fit_seconds: float
    m_data: torch.Tensor | None  # running max on the dataset: m_i (max mode), y_i (fqi.running_max)
    m_probe: torch.Tensor | None  # the same on the probe's transitions
    greedy_prev: torch.Tensor | None  # pi_i(s_t) on the dataset, for `greedy_changed`
    generator_state: torch.Tensor = field(repr=False)
    q_b_flat: torch.Tensor | None = None  # fqi.double: parameters of Q^B_{next_iteration}
    boot_flat: torch.Tensor | None = None  # fqi.target_every > 1: the target network Q^-_A
    boot_b_flat: torch.Tensor | None = None  # ... and Q^-_B with fqi.double
    y_prev: torch.Tensor | None = None  # targets.actions=all: the targets Q_{next_iteration} fits
    history: list[torch.Tensor] | None = None  # network.average > 1: the last fitted networks
    model_generator_state: torch.Tensor | None = None  # a learned model's member draws


def probe_iterations(iterations: int, count: int = 4) -> list[int]:
    """The iterations whose probe targets Figure 1 draws by default: ``count`` evenly spread over
    ``0 .. iterations - 1``, first and last included (as :func:`qmax.analysis.probe_iterations`
    picks them from a run's iterations)."""
    if iterations <= count:
        return list(range(iterations))
    picks = [round(j * (iterations - 1) / (count - 1)) for j in range(count)]
    return sorted(set(picks))


def probe_transitions(model: Model, probe: torch.Tensor, n_actions: int) -> Transitions:
    """Every action from every probe state (P, d), as transitions (A P rows, action 0 first)."""
    p = len(probe)
    s_t = probe.repeat(n_actions, 1)
    a_t = torch.arange(n_actions, dtype=torch.int64).repeat_interleave(p)
    tr = model(s_t, a_t)
    return Transitions(s_t=s_t, a_t=a_t, r_t=tr.r_t, s_tp1=tr.s_tp1, terminal_t=tr.terminal_t)


def all_action_transitions(model: Model, data: Transitions, n_actions: int) -> Transitions:
    """Every action from every dataset state (``targets.actions=all``): A N rows, action-major
    (row ``a N + n`` is action ``a`` from ``s_t[n]``). The logged action's row is the logged
    transition itself; the others' ``s_tp1``, ``r_t`` and ``terminal_t`` come from ``model``
    (a learned ensemble: its mean prediction)."""
    n = len(data)
    step = getattr(model, "mean", model)
    s_t = data.s_t.repeat(n_actions, 1)  # (A N, d)
    a_t = torch.arange(n_actions, dtype=torch.int64).repeat_interleave(n)  # (A N,)
    tr = step(s_t, a_t)
    logged = logged_rows(data, n_actions)
    s_tp1, r_t, terminal_t = tr.s_tp1.clone(), tr.r_t.clone(), tr.terminal_t.clone()
    s_tp1[logged], r_t[logged], terminal_t[logged] = data.s_tp1, data.r_t, data.terminal_t
    return Transitions(s_t=s_t, a_t=a_t, r_t=r_t, s_tp1=s_tp1, terminal_t=terminal_t)


def logged_rows(data: Transitions, n_actions: int) -> torch.Tensor:
    """The row of each logged transition among :func:`all_action_transitions`' rows. (N,)."""
    return data.a_t * len(data) + torch.arange(len(data))


def state_rows(idx: torch.Tensor, n: int, n_actions: int) -> torch.Tensor:
    """All A rows of the dataset states ``idx`` (a state's actions stay in one part of a split)."""
    return (torch.arange(n_actions).unsqueeze(1) * n + idx.unsqueeze(0)).reshape(-1)


def greedy_rollout_values(
    model: Model,
    net: QNetwork,
    s_0: torch.Tensor,
    rollout: RolloutConfig,
    backend: str,
    floor: torch.Tensor | None = None,
) -> torch.Tensor:
    """``V_MB^{greedy(net)}(s_0)`` (Eq. 4), through the compiled kernel where it applies. With
    ``floor`` (N,), a row's value may come back as ``-inf`` where it cannot exceed its floor
    (the compiled kernel on an env with a reward bound stops such rows early; the running max
    ``max(floor, v)`` is the same either way)."""
    if backend == "numba" and kernels.applies(net, model):
        return kernels.rollout_values(
            model.env, net, s_0, rollout.horizon, rollout.gamma, floor=floor
        )
    if hasattr(model, "rollout_values"):  # a model with its own rollouts (qmax.learned ensembles)
        return model.rollout_values(net.greedy, s_0, rollout.horizon, rollout.gamma)
    return rollout_values(model, net.greedy, s_0, rollout.horizon, rollout.gamma)


def greedy_episodes(
    model: Model, net: QNetwork, starts: torch.Tensor, steps: int, backend: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode lengths and termination flags of ``greedy(net)`` on ``model`` from ``starts``,
    up to ``steps`` steps, through the compiled kernel where it applies. (E,), (E,)."""
    if backend == "numba" and kernels.applies(net, model):
        return kernels.episode_lengths(model.env, net, starts, steps)
    return episode_lengths(net.greedy, model, starts, steps)


def evaluate_greedy(
    env: Env, net: QNetwork, start_states: torch.Tensor, steps: int, backend: str
) -> EvalResult:
    """Success rate and mean episode length of ``greedy(net)`` on ``env``'s equations."""
    episodes = greedy_episodes(EquationsModel(env), net, start_states, steps, backend)
    return summarise(*episodes, env.success)


def model_survival(
    env: Env, model: Model, net: QNetwork, starts: torch.Tensor, steps: int, backend: str
) -> float:
    """The fraction of ``starts`` (the dataset's episode-start states) from which ``greedy(net)``
    succeeds on the rollout model ``model`` by ``env``'s criterion within ``steps`` steps: an
    offline stand-in for the success rate, needing only the data and ``M``. A learned ensemble
    is stepped by its mean prediction (``model.mean``), so the metric draws nothing from the
    random stream its rollouts use."""
    step = getattr(model, "mean", model)
    return summarise(*greedy_episodes(step, net, starts, steps, backend), env.success).success_rate


def max_floor(m_prev: torch.Tensor | None, keep: torch.Tensor | None = None) -> torch.Tensor | None:
    """The floor below which max mode needs no rollout value (:func:`greedy_rollout_values`):
    the running max ``m_{i-1}`` (None before the first iteration), with ``-inf`` at the rows
    ``keep`` whose own value is needed (the logged rows of all-action targets: ``policy_value``)."""
    if m_prev is None:
        return None
    if keep is None:
        return m_prev
    floor = m_prev.clone()
    floor[keep] = -math.inf
    return floor


def survival_logged(cfg: QmaxConfig) -> bool:
    """Whether the runs log ``model_survival``: ``eval.survival`` when set; when null (the default),
    only where it says more than the success rate: a learned model (``dynamics=learned``), or no
    simulator (``eval=none``). Under the environment's own equations with a simulator it is the
    evaluation again from other start states (the logged resets, drawn from the same reset
    distribution), at the cost of another evaluation (13 % of the paper sweep)."""
    if cfg.eval.survival is not None:
        return cfg.eval.survival
    return cfg.dynamics.name != "equations" or not cfg.eval.simulator


def next_state_values(
    model: Model,
    net: QNetwork,
    tr: Transitions,
    rollout: RolloutConfig,
    backend: str,
    floor: torch.Tensor | None = None,
) -> torch.Tensor:
    """``v_i = V_MB^{pi_i}(s_tp1)`` on the non-terminal rows, 0 on the terminal ones. (N,).
    ``floor`` (N,): see :func:`greedy_rollout_values` (max mode passes its running max)."""
    v = torch.zeros(len(tr), dtype=torch.float64)
    live = ~tr.terminal_t
    low = None if floor is None else floor[live]
    v[live] = greedy_rollout_values(model, net, tr.s_tp1[live], rollout, backend, low)
    return v


@dataclass(frozen=True)
class Bootstrap:
    """What the bootstrapped targets of ``mode=fqi`` use at one iteration: the networks ``Q^-``
    (``b`` only with ``fqi.double``) and the remedies of the ``fqi`` config node."""

    a: QNetwork
    b: QNetwork | None
    clip: tuple[float, float] | None  # (low, high) with fqi.clip
    running_max: bool


def _target(
    mode: str,
    tr: Transitions,
    v: torch.Tensor | None,
    m_prev: torch.Tensor | None,
    boot: Bootstrap,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The mode's target ``y_i`` for ``tr`` and the new running max (max mode, fqi.running_max)."""
    if mode == "baseline":
        return targets.baseline_target(tr.r_t, v, tr.terminal_t, gamma), None
    if mode == "max":
        return targets.max_target(tr.r_t, v, m_prev, tr.terminal_t, gamma)
    if mode == "fqi":
        q_a = boot.a.q_values(tr.s_tp1).double()  # (N, A)
        if boot.b is None:
            value = q_a.amax(dim=1)  # Eq. 2: max_a Q^-(s_tp1, a)
        else:
            value = targets.double_q_value(q_a, boot.b.q_values(tr.s_tp1).double())
        y = targets.fqi_target(tr.r_t, value, tr.terminal_t, gamma)
        if boot.clip is not None:
            y = targets.clip_targets(y, tr.terminal_t, *boot.clip)
        if boot.running_max:
            y = targets.running_max(m_prev, y)
            return y, y
        return y, None
    raise ValueError(f"mode must be one of {targets.MODES}, got {mode!r}")


def run_loop(
    data: Transitions,
    cfg: QmaxConfig,
    *,
    env: Env,
    model: Model,
    on_iteration: Callable[[IterationResult, LoopState | None], None] | None = None,
    resume: LoopState | None = None,
) -> list[IterationResult]:
    """Run (or continue, from ``resume``) ``cfg.iterations`` iterations on ``data``, with rollouts
    on ``model`` and evaluation on ``env``'s equations; returns their results in order.

    ``cfg.backend``: ``"torch"`` (plain tensor ops) or ``"numba"`` (compiled kernels for the fit,
    rollouts and evaluation where they apply; see :mod:`qmax.kernels`).
    """
    mode, backend, rollout, opt, fs = cfg.mode, cfg.backend, cfg.rollout, cfg.optimizer, cfg.fit
    if mode not in targets.MODES:
        raise ValueError(f"mode must be one of {targets.MODES}, got {mode!r}")
    iterations = cfg.iterations
    generator = torch.Generator().manual_seed(cfg.seed)
    train_idx, val_idx = split_indices(len(data), fs.val_fraction, generator)
    n_a = env.n_actions
    all_actions = cfg.targets.actions == "all"
    if all_actions:  # the fitted rows: every action of every state (action-major)
        rows = all_action_transitions(model, data, n_actions=n_a)
        logged = logged_rows(data, n_a)
        train_rows = state_rows(train_idx, len(data), n_a)
        val_rows = state_rows(val_idx, len(data), n_a)
    else:
        rows, logged, train_rows, val_rows = data, None, train_idx, val_idx
    head = cfg.network.head
    norm = (
        Normalizer.of(data.s_t, rows.r_t, n_a, rollout.gamma, head)
        if cfg.network.normalize
        else None
    )
    x = inputs(rows.s_t, rows.a_t)  # (rows, d + 1) float32
    if norm is not None:  # the MLP regresses normalised targets on normalised inputs
        x = norm.inputs(x)
    x_train, x_val = x[train_rows], x[val_rows]
    shape = {"state_dim": env.state_dim, "n_actions": n_a, "head": head}

    def with_normalizer(q: QNetwork) -> QNetwork:
        q.normalizer = norm
        return q

    def new_network() -> QNetwork:
        return with_normalizer(
            QNetwork(cfg.network.hidden, cfg.network.activation, generator, **shape)
        )

    fq = cfg.fqi
    double = mode == "fqi" and fq.double
    delayed = mode == "fqi" and fq.target_every > 1
    cql_alpha = fq.cql_alpha if mode == "fqi" else 0.0
    net = new_network()
    net_b = new_network() if double else None  # Q^B: its own initialisation
    # Q^-: the networks the fqi targets bootstrap from (Q_i itself unless delayed; a delayed copy
    # is overwritten at iteration 0, so its initialisation draws nothing from the run's generator)
    spare = {"hidden": cfg.network.hidden, "activation": cfg.network.activation, **shape}

    def new_spare() -> QNetwork:
        """A network whose parameters are copied in (its initialisation draws nothing)."""
        return with_normalizer(QNetwork(generator=torch.Generator(), **spare))

    boot_a = new_spare() if delayed else net
    boot_b = new_spare() if delayed and double else net_b
    clip = targets.clip_bounds(rows.r_t, rollout.gamma) if mode == "fqi" and fq.clip else None
    simulate = cfg.eval.simulator
    start_states = (
        env.reset_states(cfg.eval.episodes, torch.Generator().manual_seed(cfg.eval.seed))
        if simulate
        else None
    )
    probe_tr = probe_transitions(model, env.probe.states(cfg.eval.probe_points), env.n_actions)
    probed = set(range(iterations)) if cfg.eval.probe_all else set(probe_iterations(iterations))
    survival_starts = data.s_t[episode_starts(data)]  # (E_data, d): the logged resets
    with_survival = survival_logged(cfg)
    # a learned model's own random stream (members_use=random_*): saved with the resume state
    model_generator = getattr(model, "generator", None)
    gamma = rollout.gamma

    def fit_one(q: QNetwork, y32: torch.Tensor) -> FitResult:
        return fit(
            q, x_train, y32[train_rows], x_val, y32[val_rows],
            lr=opt.lr, betas=tuple(opt.betas), eps=opt.eps,
            batch_size=fs.batch_size, patience=fs.patience,
            max_epochs=fs.max_epochs, generator=generator, backend=backend, cql_alpha=cql_alpha,
        )  # fmt: skip

    def fit_to(y: torch.Tensor) -> tuple[FitResult, float]:
        """Fit Q (and Q^B with fqi.double) to ``y``; the result is Q's (Q^A's)."""
        nonlocal net, net_b
        if not fs.warm_start:
            net = new_network()
            net_b = new_network() if double else None
        t0 = time.perf_counter()
        y32 = (y if norm is None else y / norm.out_scale).to(x.dtype)
        result = fit_one(net, y32)
        if net_b is not None:
            fit_one(net_b, y32)
        if norm is not None:  # the fit's errors in the targets' own units
            s2 = norm.out_scale**2
            result = dataclasses.replace(
                result, train_mse=result.train_mse * s2, val_mse=result.val_mse * s2
            )
        return result, time.perf_counter() - t0

    n_avg = cfg.network.average
    history: list[torch.Tensor] = []  # parameters of the last n_avg fitted networks, oldest first

    def remember() -> None:
        if n_avg > 1:
            history.append(net.flat.clone())
            del history[:-n_avg]

    def policy_network() -> QNetwork:
        """pi_i's network: Q_i, or the mean of Q_i .. Q_{i-n+1} (network.average = n)."""
        if n_avg == 1:
            return net
        members = []
        for flat in history:
            q = new_spare()
            q.flat.copy_(flat)
            members.append(q)
        return average(members)

    if resume is None:
        fit_result, fit_seconds = fit_to(rows.r_t)  # Q_0: the immediate rewards
        remember()
        m_data = m_probe = greedy_prev = None
        y_prev = rows.r_t if all_actions else None  # what Q_i was fitted to (agreement)
        first = 0
    else:
        net.flat.copy_(resume.q_flat)
        if net_b is not None:
            net_b.flat.copy_(resume.q_b_flat)
        if delayed:
            boot_a.flat.copy_(resume.boot_flat)
            if double:
                boot_b.flat.copy_(resume.boot_b_flat)
        generator.set_state(resume.generator_state)
        if model_generator is not None and resume.model_generator_state is not None:
            model_generator.set_state(resume.model_generator_state)
        fit_result, fit_seconds = resume.fit, resume.fit_seconds
        m_data, m_probe, greedy_prev = resume.m_data, resume.m_probe, resume.greedy_prev
        y_prev = resume.y_prev
        history = list(resume.history or [])
        first = resume.next_iteration

    results = []
    for i in range(first, iterations):
        t_start = time.perf_counter()
        t0 = time.perf_counter()
        pnet = policy_network()  # pi_i = greedy(pnet)
        # max mode: v_i counts only through max(m_{i-1}, v_i), except on the logged transitions
        # (policy_value): the other actions' rows (all-action targets) and the probe's rollouts
        # may stop where they cannot exceed m_{i-1}
        floor = max_floor(m_data, logged) if mode == "max" and logged is not None else None
        v_rows = next_state_values(model, pnet, rows, rollout, backend, floor)
        v = v_rows if logged is None else v_rows[logged]  # the logged transitions' v_i
        # the probe's targets: max mode's running max needs them at every iteration, fqi's cost
        # no rollout, baseline's only where they are logged (probe_iterations)
        probe_now = mode != "baseline" or i in probed
        v_probe = (
            next_state_values(
                model,
                pnet,
                probe_tr,
                rollout,
                backend,
                max_floor(m_probe) if mode == "max" else None,
            )
            if mode != "fqi" and probe_now
            else None
        )
        t_rollout = time.perf_counter() - t0

        policy_value = float(targets.bootstrap(data.r_t, v, data.terminal_t, gamma).mean())
        if delayed and targets.target_network_due(i, fq.target_every):
            boot_a.flat.copy_(net.flat)  # the target network Q^- <- Q_i
            if double:
                boot_b.flat.copy_(net_b.flat)
        boot = Bootstrap(
            a=boot_a if delayed else net,
            b=(boot_b if delayed else net_b) if double else None,
            clip=clip,
            running_max=mode == "fqi" and fq.running_max,
        )
        y, m_data = _target(mode, rows, v_rows, m_data, boot, gamma)
        y_probe, m_probe = (
            _target(mode, probe_tr, v_probe, m_probe, boot, gamma) if probe_now else (None, None)
        )

        t0 = time.perf_counter()
        ev = evaluate_greedy(env, pnet, start_states, cfg.eval.steps, backend) if simulate else None
        t_eval = time.perf_counter() - t0
        t0 = time.perf_counter()
        survival = (
            model_survival(env, model, pnet, survival_starts, cfg.eval.steps, backend)
            if with_survival
            else None
        )
        t_survival = time.perf_counter() - t0

        q = pnet.q_values(data.s_t)  # (N, A)
        greedy = greedy_actions(q)
        metrics = {
            "target_mean": float(y.mean()),
            "policy_value": policy_value,
            "fit_train_mse": fit_result.train_mse,
            "fit_val_mse": fit_result.val_mse,
            "fit_epochs": float(fit_result.epochs),
            "fit_best_epoch": float(fit_result.best_epoch),
            "action_gap_median": float(action_gap(q).median()),
            "time_fit_s": fit_seconds,
            "time_rollout_s": t_rollout,
        }
        if survival is not None:
            metrics["model_survival"] = survival
            metrics["time_survival_s"] = t_survival
        if ev is not None:
            metrics["success_rate"] = ev.success_rate
            metrics["mean_episode_length"] = ev.mean_episode_length
            metrics["time_eval_s"] = t_eval
        if all_actions:
            metrics["target_mean_logged"] = float(y[logged].mean())
            # does pi_i = greedy(Q_i) pick the action its own targets y_{i-1} rank first?
            y_best = greedy_actions(y_prev.view(n_a, -1).T)  # (N,)
            metrics["target_greedy_agreement"] = float((greedy == y_best).double().mean())
        if fit_result.val_mse > 0:
            metrics["action_gap_over_rmse"] = metrics["action_gap_median"] / math.sqrt(
                fit_result.val_mse
            )
        if fit_result.val_cql_gap is not None:
            metrics["fit_val_cql_gap"] = fit_result.val_cql_gap
        if greedy_prev is not None:
            metrics["greedy_changed"] = float((greedy != greedy_prev).double().mean())
        greedy_prev = greedy
        result = IterationResult(
            iteration=i,
            metrics=metrics,
            q_state=pnet.state_dict(),
            probe_targets=None if y_probe is None else y_probe.view(env.n_actions, -1).clone(),
        )

        if i + 1 < iterations:
            fit_result, fit_seconds = fit_to(y)  # Q_{i+1}
            remember()
            y_prev = y if all_actions else None
        metrics["time_iteration_s"] = time.perf_counter() - t_start
        evaluated = (
            f"success {ev.success_rate:.3f}  len {ev.mean_episode_length:7.1f}"
            if ev is not None
            else f"model_survival {survival:.3f}"
            if survival is not None
            else "no evaluation"
        )
        log.info(
            "iter %3d/%d  target_mean %8.3f  policy_value %8.3f  %s  val_mse %.4f  epochs %4d  %.1fs",
            i, iterations - 1, metrics["target_mean"], policy_value, evaluated,
            metrics["fit_val_mse"], int(metrics["fit_epochs"]), metrics["time_iteration_s"],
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
                model_generator_state=(
                    None if model_generator is None else model_generator.get_state()
                ),
                q_b_flat=None if net_b is None else net_b.flat.clone(),
                boot_flat=boot_a.flat.clone() if delayed else None,
                boot_b_flat=boot_b.flat.clone() if delayed and double else None,
                y_prev=y_prev,
                history=list(history) if n_avg > 1 else None,
            )
        if on_iteration is not None:
            on_iteration(result, state)
        results.append(result)
    return results
