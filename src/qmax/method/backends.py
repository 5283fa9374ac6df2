"""The one place that chooses the compiled (numba) or the torch path for a policy's rollouts,
episodes, evaluation and model survival.

The rule: ``backend="numba"``, a Q-network's greedy policy (an actor's, :mod:`qmax.method.actor`,
has its own rule: below) with one hidden layer, and a rollout model that
declares compiled kernels: ``model.kernels`` for its rollouts (an environment's equations do; a
learned ensemble does in every use, a random member per step as torch's loop and draws around a
compiled step, :attr:`qmax.models.learned.LearnedModel.kernels`), which then run through the model's own
``model.compiled_rollouts``; ``model.episode_kernels`` for the episodes of its point prediction
and ``model_survival`` (the equations; a learned ensemble's mean), which then run through
``model.compiled_episodes``. Everything else goes through the model's
own torch rollouts (``model.rollout_values``) and the torch evaluator. An actor's rollouts on
the equations run in :mod:`qmax.compiled.actor`, on a learned ensemble in its kernels with the
actor's policy (``model.actor_kernels``; :func:`compiled_actor_rollouts`), and so do its
episodes there; its episodes on the equations run on torch. The torch path is the
definition; the kernels (:mod:`qmax.compiled.kernels`, :mod:`qmax.compiled.learned`) compute the same
numbers faster. The fit makes the same choice for its epochs (:func:`compiled_fit`).

A rollout model (:class:`qmax.method.rollout.RolloutModel`) is a one-step ``model(s_t, a_t) ->
Transition`` that also declares ``kernels`` and ``episode_kernels`` (bool), ``mean`` (its point
prediction, itself for the equations), ``generator`` (its own random stream, or None),
``rollout_values``, ``compiled_rollouts`` and ``compiled_episodes``.
"""

from __future__ import annotations

import torch

from qmax.choices import ACTION_INPUT, BACKENDS
from qmax.compiled import actor as compiled_actor
from qmax.data import Transitions
from qmax.envs import Env
from qmax.method import evaluate as evaluate_mod
from qmax.method import targets
from qmax.method.actor import Actor
from qmax.method.evaluate import EvalResult, episode_lengths, summarise
from qmax.method.networks import QNetwork
from qmax.method.rollout import RolloutModel
from qmax.models.equations import EquationsModel


def _check(backend: str) -> None:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


def compiled_rollouts(net: QNetwork, model: RolloutModel, backend: str) -> bool:
    """Whether ``greedy(net)``'s rollouts and episodes on ``model`` run in the compiled kernels."""
    _check(backend)
    return (
        backend == "numba" and isinstance(net, QNetwork) and len(net.hidden) == 1 and model.kernels
    )


def compiled_episodes(net: QNetwork, model: RolloutModel, backend: str) -> bool:
    """Whether ``greedy(net)``'s episodes on ``model`` (the evaluator, ``model_survival``) run in
    the compiled kernels: the same rule with ``model.episode_kernels``."""
    _check(backend)
    if isinstance(net, Actor):  # a learned ensemble's kernels with the actor's policy
        return _learned_actor_kernels(net, model, backend)
    return (
        backend == "numba"
        and isinstance(net, QNetwork)
        and len(net.hidden) == 1
        and model.episode_kernels
    )


def _learned_actor_kernels(net: Actor, model: RolloutModel, backend: str) -> bool:
    return (
        backend == "numba"
        and bool(getattr(model, "actor_kernels", False))
        and compiled_actor.supported_shape(net)
    )


def compiled_actor_rollouts(net, model: RolloutModel, backend: str) -> bool:
    """Whether an actor's rollouts on ``model`` run compiled: the ``numba`` backend and an actor
    of one hidden layer, on the equations of an env with box twins (:mod:`qmax.compiled.actor`)
    or on a learned model whose kernels take an actor (``model.actor_kernels``:
    :mod:`qmax.compiled.learned`)."""
    _check(backend)
    if not (backend == "numba" and isinstance(net, Actor)):
        return False
    if isinstance(model, EquationsModel):
        return compiled_actor.supported(model.env, net)
    return _learned_actor_kernels(net, model, backend)


def compiled_fit(net: QNetwork, backend: str, cql_alpha: float) -> bool:
    """Whether the fit's epochs run in the compiled kernel (the CQL term: action-input head only)."""
    _check(backend)
    return (
        backend == "numba" and len(net.hidden) == 1 and (cql_alpha == 0 or net.head == ACTION_INPUT)
    )


def rollout_values(
    model: RolloutModel,
    net: QNetwork,
    s_0: torch.Tensor,
    horizon: int,
    gamma: float,
    backend: str,
    floor: torch.Tensor | None = None,
) -> torch.Tensor:
    """``V_MB^{greedy(net)}(s_0)`` (Eq. 4): (N, d) -> (N,) float64. With ``floor`` (N,), a row's
    value may come back as ``-inf`` where it cannot exceed its floor (the compiled kernel on an
    env with a reward bound stops such rows early; the running max ``max(floor, v)`` is the same
    either way; a learned model's kernels stop early where it bounds its rewards:
    :attr:`qmax.models.learned.LearnedModel.reward_max`)."""
    if compiled_rollouts(net, model, backend):
        return model.compiled_rollouts(net, s_0, horizon, gamma, floor)
    if compiled_actor_rollouts(net, model, backend):
        if isinstance(model, EquationsModel):  # exact values: max(floor, v) the same
            return compiled_actor.rollout_values(model.env, net, s_0, horizon, gamma)
        return model.compiled_rollouts(net, s_0, horizon, gamma, floor)
    return model.rollout_values(net.greedy, s_0, horizon, gamma)


def next_state_values(
    model: RolloutModel,
    net: QNetwork,
    tr: Transitions,
    horizon: int,
    gamma: float,
    backend: str,
    floor: torch.Tensor | None = None,
) -> torch.Tensor:
    """``v = V_MB^{greedy(net)}(s_tp1)`` on the non-terminal rows of ``tr``, 0 on the terminal
    ones: (N,). ``floor`` (N,): see :func:`rollout_values`."""
    v = torch.zeros(len(tr), dtype=torch.float64)
    live = ~tr.terminal_t
    low = None if floor is None else floor[live]
    v[live] = rollout_values(model, net, tr.s_tp1[live], horizon, gamma, backend, low)
    return v


def policy_value(
    model: RolloutModel, net: QNetwork, data: Transitions, horizon: int, gamma: float, backend: str
) -> float:
    """``mean_t (r_t + gamma V_MB^{greedy(net)}(s_tp1))`` (terminal: ``r_t``) on ``model``."""
    v = next_state_values(model, net, data, horizon, gamma, backend)
    return targets.policy_value(data.r_t, v, data.terminal_t, gamma)


def episodes(
    model: RolloutModel, net: QNetwork, starts: torch.Tensor, steps: int, backend: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode lengths (capped at ``steps``) and termination flags of ``greedy(net)`` on
    ``model``'s point prediction (``model.mean``: the equations are their own; a learned
    ensemble's mean draws nothing from its random stream) from ``starts``: (E,) int64, (E,) bool."""
    if compiled_episodes(net, model, backend):
        return model.compiled_episodes(net, starts, steps)
    return episode_lengths(net.greedy, model.mean, starts, steps)


def evaluate(env: Env, net: QNetwork, starts: torch.Tensor, steps: int, backend: str) -> EvalResult:
    """Success rate and mean episode length of ``greedy(net)`` on ``env``'s equations from the
    start states ``starts`` (E, d); for a problem known only through Gymnasium
    (``env.observed``), in Gymnasium itself from the reset seeds ``starts`` (E,) int64
    (:func:`qmax.method.evaluate.in_gymnasium`, on torch: no kernels there)."""
    if env.observed:
        return evaluate_mod.in_gymnasium(net.greedy, env.gym_id, starts, steps, env.success_return)
    if env.success == "upright":  # torch: the kernels count lengths, not settled states
        return evaluate_mod.settled_episodes(
            net.greedy, EquationsModel(env).mean, starts, steps, env.settled, env.settle_steps
        )
    return summarise(*episodes(EquationsModel(env), net, starts, steps, backend), env.success)


def survival(
    env: Env, model: RolloutModel, net: QNetwork, starts: torch.Tensor, steps: int, backend: str
) -> float:
    """``model_survival``: the fraction of ``starts`` (the dataset's episode-start states) from
    which ``greedy(net)`` succeeds on the rollout model by ``env``'s criterion within ``steps``
    steps, an offline stand-in for the success rate: the episodes of :func:`episodes` (the
    model's point prediction steps, so the metric draws nothing from the model's random
    stream)."""
    if env.success == "upright":
        return evaluate_mod.settled_episodes(
            net.greedy, model.mean, starts, steps, env.settled, env.settle_steps
        ).success_rate
    return summarise(*episodes(model, net, starts, steps, backend), env.success).success_rate
