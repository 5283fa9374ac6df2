"""The iteration loop of model-based-target Q-learning: the only place that holds state.

``Q_0`` is fitted to the immediate rewards. Then for ``i = 0 .. iterations-1``:

1. ``pi_i = greedy(Q_i)`` (or of the mean of the last networks, ``network.average``);
2. ``v_i = V_MB^{pi_i}(s_tp1)`` for every non-terminal next state (Eq. 4), and the probe's;
3. the mode's targets ``y_i`` (:mod:`qmax.loop.modes`) and ``policy_value = mean(r_t + gamma v_i)``;
4. the success rate of ``pi_i`` on the environment's equations (with a simulator),
   ``model_survival`` (where logged) and the diagnostics (:mod:`qmax.loop.diagnostics`);
5. ``Q_{i+1}`` fitted to ``y_i`` (skipped after the last iteration: it would not be evaluated),
   and with ``policy.distill`` the policy ``C_{i+1}`` to the best actions of ``y_i`` (with
   ``policy.acting_states`` also at states where ``pi_i`` acts: :mod:`qmax.loop.acting`).

Every iteration's numbers go to ``on_iteration`` with the state needed to continue from
iteration ``i + 1`` (None after the last), so a caller can log and checkpoint without this
module knowing about MLflow. The loop gets plain settings (:class:`qmax.loop.Settings`), the
environment and the rollout model; it never names a particular one.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from qmax.choices import probe_iterations
from qmax.data import Transitions, episode_starts
from qmax.envs import Env
from qmax.loop import diagnostics, modes, reuse
from qmax.loop.acting import acting_states
from qmax.loop.learner import Learner
from qmax.loop.rows import fit_rows, probe_transitions
from qmax.loop.settings import Settings
from qmax.loop.state import LoopState
from qmax.method import backends, distill, targets
from qmax.method.rollout import RolloutModel, UniformPolicy

log = logging.getLogger("qmax.loop")


@dataclass(frozen=True)
class IterationResult:
    """Everything measured about ``Q_i`` / ``pi_i`` in iteration ``i``."""

    iteration: int
    metrics: dict[str, float]  # the per-iteration metrics (names as logged)
    q_state: dict[str, torch.Tensor]  # state_dict of Q_i
    probe_targets: torch.Tensor | None  # (A, P) float64: y_i of (probe state, action a); None
    # where the probe was not computed (baseline mode outside probe_iterations, eval.probe_all=false)


CLONE_STREAM = 7_919  # the cloned policy's random stream: seed + this (apart from the run's)
RANDOM_STREAM = 104_729  # targets.random_rollouts' stream: seed + this


def scheduled(iterations: int, every: int) -> set[int]:
    """The iterations of a diagnostic's schedule: ``0, every, 2 every, ..`` and the last
    (``every`` 0: none)."""
    if every == 0 or iterations == 0:
        return set()
    return {*range(0, iterations, every), iterations - 1}


def _joined(
    bound: torch.Tensor | None, v: torch.Tensor, logged, data: Transitions, gamma: float
) -> tuple[torch.Tensor, float]:
    """The bound ``max(bound, v)`` with a policy's rollout values ``v`` from every fitted row
    joined (None: ``v``), and that policy's ``policy_value`` on the logged rows (``logged``:
    their rows among the fitted ones; None: all of them)."""
    joined = v if bound is None else torch.maximum(bound, v)
    v_logged = v if logged is None else v[logged]
    return joined, targets.policy_value(data.r_t, v_logged, data.terminal_t, gamma)


def run_loop(
    data: Transitions,
    s: Settings,
    *,
    env: Env,
    model: RolloutModel,
    on_iteration: Callable[[IterationResult, LoopState | None], None] | None = None,
    resume: LoopState | None = None,
) -> list[IterationResult]:
    """Run (or continue, from ``resume``) ``s.iterations`` iterations on ``data``, with rollouts
    on ``model`` and evaluation on ``env``'s equations; returns their results in order."""
    mode = modes.get(s.mode, s.max_rule)
    generator = torch.Generator().manual_seed(s.seed)  # split, initialisations, mini-batches
    fr = fit_rows(
        data, model, env.n_actions, all_actions=s.all_actions, val_fraction=s.fit.val_fraction,
        generator=generator, normalize=s.network.normalize, gamma=s.gamma, head=s.network.head,
    )  # fmt: skip
    rows, logged, n_a = fr.rows, fr.logged, env.n_actions
    # targets.data_returns: the data's own K-step returns, a lower bound in max mode's running
    # max from the start (on the logged rows; -inf elsewhere)
    starts_mask = episode_starts(data)  # (N,) bool: the logged resets
    bound = None
    if s.data_returns:
        g = targets.logged_returns(
            data.r_t, data.terminal_t, starts_mask, s.horizon, s.gamma,
            float(data.r_t.min()),
        )  # fmt: skip
        bound = g if logged is None else torch.full((len(rows),), -math.inf, dtype=torch.float64)
        if logged is not None:
            bound[logged] = g
    data_bound = bound  # the data's part of the bound (data_return_active)
    learner = Learner(s, fr, env.state_dim, n_a, generator, states=data.s_t, periodic=env.periodic)
    ev = s.eval
    starts = (  # the evaluation's start states, or Gymnasium's reset seeds (env.observed)
        None if not ev.simulator
        else torch.arange(ev.seed, ev.seed + ev.episodes, dtype=torch.int64) if env.observed
        else env.reset_states(ev.episodes, torch.Generator().manual_seed(ev.seed))
    )  # fmt: skip
    probe_tr = probe_transitions(model, env.probe.states(ev.probe_points), n_a)
    probed = (
        set(range(s.iterations)) if ev.probe_all else set(probe_iterations(range(s.iterations)))
    )
    if ev.probe_every is not None:  # the user's schedule, in every mode (0: no probe)
        probed = scheduled(s.iterations, ev.probe_every)
    surveyed = scheduled(s.iterations, ev.survival_every or 1) if ev.survival else set()
    starts_data = data.s_t[starts_mask]  # (E_data, d): the logged resets
    survival_starts = starts_data[: ev.survival_starts]  # the first ones (None: all)
    values = lambda tr, net, floor=None: backends.next_state_values(  # noqa: E731
        model, net, tr, s.horizon, s.gamma, s.backend, floor
    )
    walked = reuse.Walked()  # the previous iteration's policy and what depended on it alone
    # more policies' rollouts from every fitted row join the bound (any policy's value is a
    # lower bound of the optimal one on the model); their policy_value: iteration 0's metric
    cloned_value = random_value = None
    if s.cloned_policy and resume is None:  # a policy cloned from the logged actions
        stream = torch.Generator().manual_seed(s.seed + CLONE_STREAM)
        v_clone = values(rows, learner.cloned_policy(data.s_t, data.a_t, stream))
        bound, cloned_value = _joined(bound, v_clone, logged, data, s.gamma)
    if s.random_rollouts and resume is None:  # uniformly random actions
        stream = torch.Generator().manual_seed(s.seed + RANDOM_STREAM)
        v_random = values(rows, UniformPolicy(n_a, stream))
        bound, random_value = _joined(bound, v_random, logged, data, s.gamma)

    if resume is None:
        fit_result, fit_seconds = learner.fit_to(rows.r_t)  # Q_0: the immediate rewards
        # C_0 (policy.distill): the immediate rewards' best actions
        distilled, distill_seconds = (
            learner.fit_policy(rows.r_t) if s.policy.distill else (None, 0.0)
        )
        # the mode's running state (max: m_i), from the lower bounds known before any rollout
        # (None without them: the paper's m_{-1} = -inf)
        m_data, m_probe, greedy_prev = bound, None, None
        y_prev = rows.r_t if s.all_actions else None  # what Q_i was fitted to (agreement)
        best_value = None  # the highest policy_value so far
        first = 0
    else:
        learner.restore(resume)
        generator.set_state(resume.generator_state)
        if model.generator is not None and resume.model_generator_state is not None:
            model.generator.set_state(resume.model_generator_state)
        fit_result, fit_seconds = resume.fit, resume.fit_seconds
        m_data, m_probe, greedy_prev = resume.m_data, resume.m_probe, resume.greedy_prev
        y_prev, first = resume.y_prev, resume.next_iteration
        best_value = resume.best_value
        distilled = None if resume.distill is None else distill.DistillResult(**resume.distill)
        distill_seconds = resume.distill_seconds

    results = []
    for i in range(first, s.iterations):
        t_start = t0 = time.perf_counter()
        pnet = learner.policy()  # pi_i = greedy(pnet)
        # the previous policy to the bit, on a deterministic model: what depends on the policy
        # alone is the previous iteration's (qmax.loop.reuse)
        walked.start(reuse.policy_digest(pnet) if model.deterministic else None)
        # the mode's floor: rows that cannot matter may stop early (never the logged rows
        # behind policy_value; with data targets every row is one of them)
        floor_rows = mode.floor(m_data, logged) if logged is not None else None
        v_rows = walked.once("rows", values, rows, pnet, floor_rows, floor=floor_rows).clone()
        v = v_rows if logged is None else v_rows[logged]  # the logged transitions' v_i
        probe_now = (
            i in probed
            if ev.probe_every is not None
            else (mode.probe_every_iteration or i in probed)
        )
        floor_probe = mode.floor(m_probe)
        v_probe = (
            walked.once("probe", values, probe_tr, pnet, floor_probe, floor=floor_probe).clone()
            if probe_now and mode.probe_rollouts
            else None
        )
        t_rollout = time.perf_counter() - t0

        policy_value = targets.policy_value(data.r_t, v, data.terminal_t, s.gamma)
        improved = best_value is None or policy_value > best_value  # ties: the earliest
        best_value = policy_value if improved else best_value
        extra = {"improved": improved} if mode.takes_improved else {}
        boot = learner.bootstrap(i)
        y, m_data = mode.targets(rows, v_rows, m_data, boot, s.gamma, **extra)
        y_probe, m_probe = (
            mode.targets(probe_tr, v_probe, m_probe, boot, s.gamma, **extra)
            if probe_now
            else (None, None)
        )

        t0 = time.perf_counter()
        evaluation = (
            walked.once("evaluation", backends.evaluate, env, pnet, starts, ev.steps, s.backend)
            if ev.simulator
            else None
        )
        t_eval = time.perf_counter() - t0
        t0 = time.perf_counter()
        survival = (
            walked.once(
                "survival",
                backends.survival,
                env,
                model,
                pnet,
                survival_starts,
                ev.steps,
                s.backend,
            )  # fmt: skip
            if i in surveyed
            else None
        )
        t_survival = time.perf_counter() - t0
        t0 = time.perf_counter()
        select_value = (  # the episode starts' value at the selection's own horizon
            float(
                walked.once(
                    "select",
                    backends.rollout_values,
                    model,
                    pnet,
                    starts_data,
                    ev.select_horizon,
                    ev.select_gamma,
                    s.backend,
                ).mean()
            )  # fmt: skip
            if ev.select_horizon is not None
            else None
        )
        t_select = time.perf_counter() - t0
        # with a distilled policy, Q_i's own values give the gap and the agreement diagnostics
        q_net = learner.net if s.policy.distill else pnet
        metrics, greedy_prev = diagnostics.iteration_metrics(
            y=y, policy_value=policy_value, fit=fit_result, fit_seconds=fit_seconds,
            rollout_seconds=t_rollout, q=q_net.q_values(data.s_t), greedy_prev=greedy_prev,
            evaluation=evaluation, eval_seconds=t_eval, survival=survival,
            survival_seconds=t_survival,
            all_actions=diagnostics.AllActionTargets(y, logged, y_prev, n_a) if s.all_actions else None,
            acting=(pnet.nearest if s.policy.actor else pnet.greedy)(data.s_t) if s.policy.distill else None,
            distilled=distilled, distill_seconds=distill_seconds, actor_fit=learner.actor_fit,
            select_value=select_value, select_seconds=t_select,
        )  # fmt: skip
        # the model's own checks of pi_i (a learned model against the true equations)
        t0 = time.perf_counter()
        checks = dict(
            walked.once(
                "checks", model.iteration_metrics, pnet, data, policy_value, s.horizon, s.gamma,
                s.backend,
            )
        )  # fmt: skip
        if "time_model_check_s" in checks:  # this iteration's time (~0 where taken over)
            checks["time_model_check_s"] = time.perf_counter() - t0
        result = IterationResult(
            iteration=i,
            metrics=metrics,
            q_state=pnet.state_dict(),
            probe_targets=None if y_probe is None else y_probe.view(n_a, -1).clone(),
        )
        last = i + 1 == s.iterations
        if not last:
            fit_result, fit_seconds = learner.fit_to(y)  # Q_{i+1}
            acting = None
            if s.policy.acting_states:  # where pi_i acts, labelled with its improvement
                t0 = time.perf_counter()
                acting = walked.once(
                    "acting", acting_states, model, pnet, data.s_t, s.policy.acting_states,
                    n_a, s.horizon, s.gamma, s.backend, s.seed,
                )  # fmt: skip
                metrics["acting_changed"] = acting.changed
                metrics["time_acting_s"] = time.perf_counter() - t0
            if s.policy.distill:  # C_{i+1}: the best actions of y_i (and acting's labels)
                distilled, distill_seconds = learner.fit_policy(y, acting)
            y_prev = y if s.all_actions else None
        if survival is not None and ev.survival_starts is not None:
            metrics["model_survival_starts"] = float(survival_starts.shape[0])
        if data_bound is not None:  # where the running max is the data's return
            known = torch.isfinite(data_bound)
            metrics["data_return_active"] = float(
                (m_data[known] == data_bound[known]).double().mean()
            )
        if cloned_value is not None and i == 0:
            metrics["cloned_policy_value"] = cloned_value
        if random_value is not None and i == 0:
            metrics["random_policy_value"] = random_value
        metrics["time_iteration_s"] = time.perf_counter() - t_start
        metrics.update(checks)
        log.info("%s", diagnostics.summary_line(i, s.iterations, metrics))
        state = None  # after the last iteration: nothing to continue (Q_{i+1} is not fitted)
        if not last:
            state = LoopState(
                next_iteration=i + 1, fit=fit_result, fit_seconds=fit_seconds,
                m_data=m_data, m_probe=m_probe, greedy_prev=greedy_prev,
                generator_state=generator.get_state(),
                model_generator_state=None if model.generator is None else model.generator.get_state(),
                y_prev=y_prev, best_value=best_value,
                distill=None if distilled is None else dataclasses.asdict(distilled),
                distill_seconds=distill_seconds, **learner.saved(),
            )  # fmt: skip
        if on_iteration is not None:
            on_iteration(result, state)
        results.append(result)
    return results
