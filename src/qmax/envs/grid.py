"""A continuous-action environment as the method sees it: a grid of candidate actions.

The method's greedy policy is ``pi(s) = argmax_a Q(s, a)``. Over a box action ``[low, high]``
it is taken over ``G`` candidate actions, evenly spaced and both bounds included::

    u_i = float32(low + i (high - low) / (G - 1)),   i = 0 .. G - 1

(each rounded to float32: the action a Gymnasium controller sends). The grid view of a
continuous :class:`~qmax.envs.base.Env` is a discrete ``Env`` of ``G`` actions whose action
``i`` is the torque or force ``u_i`` (:attr:`~qmax.envs.base.Env.action_values`): its step,
reward and termination are the continuous env's at ``u_i``, so every part of the method that
works on a discrete env (the rollouts and their compiled kernels, the targets for every action,
the distilled policy, the evaluation, the exported controller) works on it unchanged, with the
Q-network's action input the index ``i`` (an affine function of ``u_i``). Ties go to the lowest
index, i.e. the lowest action. The data's actions are grid actions too (a random policy's are
uniform over the grid; a controller's are rounded to the nearest grid action), so the peers
learn from exactly the transitions the method does.

The compiled twins must be module-level jitted functions (the kernels import them by name), so
each continuous env module defines its grid and the grid twins at module level
(``GRID_POINTS``, ``grid_step_nb`` ..) and builds its view with :func:`view`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from qmax.envs.base import Env

POINTS = 21  # G: 21 candidates, a step of a twentieth of the interval (0.2 N m for the pendulum)


def values(bounds: tuple[float, float], points: int = POINTS) -> np.ndarray:
    """The grid ``u_i = float32(low + i (high - low) / (G - 1))``, both bounds exact: (G,)
    float64 holding float32 values."""
    low, high = bounds
    if points < 2:
        raise ValueError(f"an action grid needs at least 2 points, got {points}")
    u = low + np.arange(points, dtype=np.float64) * ((high - low) / (points - 1))
    u[-1] = high
    return u.astype(np.float32).astype(np.float64)


def names(grid: np.ndarray, what: str) -> tuple[str, ...]:
    """The grid actions' names, ``"<what> <u_i>"`` (e.g. ``torque -2``, ``torque 0.2``)."""
    return tuple(f"{what} {float(u):g}" for u in grid)


def view(
    env: Env,
    grid: np.ndarray,
    *,
    step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
    jit_step: Any,
    jit_reward: Any,
    jit_terminal: Any,
    **changes,
) -> Env:
    """The discrete view of the continuous ``env`` on ``grid`` (:func:`values`): action ``i`` is
    ``grid[i]``. ``step`` (default: the env's at the grid action) and the compiled twins are the
    module's (their grid a module-level constant); ``changes`` replace other fields (e.g. the
    success's ``settled``)."""
    if not env.continuous:
        raise ValueError(f"{env.name}: a grid view needs a continuous env")
    low, high = env.action_bounds
    if not (grid.ndim == 1 and grid[0] == low and grid[-1] == high and np.all(np.diff(grid) > 0)):
        raise ValueError(f"{env.name}: the grid must rise from {low} to {high}")
    table = torch.from_numpy(grid.copy())

    def at(a_t: torch.Tensor) -> torch.Tensor:
        return at_index(table, a_t)

    def grid_step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
        return env.step(s_t, at(a_t))

    def grid_reward(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
        return env.reward(s_t, at(a_t), s_tp1)

    return dataclasses.replace(
        env,
        action_names=names(grid, env.action_names[0]),
        step=step or grid_step,
        reward=grid_reward,
        jit_step=jit_step,
        jit_reward=jit_reward,
        jit_terminal=jit_terminal,
        action_bounds=None,
        action_values=tuple(float(u) for u in grid),
        **changes,
    )


def at_index(table: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """The box action of candidate index ``a_t`` on the grid ``table`` (G,) float64: a whole
    index (an integer tensor) is ``table[a]``; a real index ``a`` in ``[0, G - 1]`` (a float
    tensor: an actor's, :mod:`qmax.method.actor`) is interpolated between its neighbours,

        u(a) = table[k] + (a - k) (table[k + 1] - table[k]),   k = min(floor(a), G - 2),

    which is ``table[a]`` exactly at a whole ``a`` (the difference of neighbouring grid values is
    exact in float64) and rises with ``a``. Indices outside ``[0, G - 1]`` are clamped into it.
    (...) -> (...) float64."""
    if not a_t.is_floating_point():
        return table[a_t.long()]
    a = a_t.to(torch.float64).clamp(0.0, len(table) - 1.0)
    k = a.floor().clamp(max=len(table) - 2).long()
    return table[k] + (a - k) * (table[k + 1] - table[k])


def nearest(grid: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The index of the grid action nearest to each action ``u`` (...) (ties: the lower): (...)
    int64. A controller's continuous action is logged as this grid action."""
    u = np.clip(np.asarray(u, dtype=np.float64), grid[0], grid[-1])
    i = np.searchsorted(grid, u)  # grid[i - 1] < u <= grid[i]
    i = np.clip(i, 1, len(grid) - 1)
    lower_closer = (u - grid[i - 1]) <= (grid[i] - u)
    return np.where(lower_closer, i - 1, i).astype(np.int64)
