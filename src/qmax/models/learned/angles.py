"""Angles as angles in the learned model (``dynamics.angles=sincos``; PETS' practice).

A state variable in :attr:`qmax.envs.Env.periodic` is an angle that the true dynamics keep in
``[-pi, pi]``. Regressed as a real number, its change jumps by ``~2 pi`` whenever it crosses
``+-pi``, which no smooth function of the inputs predicts (on acrobot's random data: 41 % of the
variance of ``theta2``'s change). So, for each periodic variable ``j``:

* the members' input carries ``(sin s_j, cos s_j)`` in its place (:func:`features`);
* the target is the wrapped change ``wrap(s_tp1,j - s_t,j)`` (:func:`wrapped_change`);
* the next state is wrapped: ``s_tp1,j = wrap(s_t,j + delta_j)``;
* errors are wrapped differences (:func:`difference`).

``wrap(x) = y - 2 pi floor(y / (2 pi)) - pi`` with ``y = x + pi``: into ``[-pi, pi)``.
With no periodic variable every function here is the identity of the raw model.
"""

from __future__ import annotations

import math

import torch

PI = math.pi
TWO_PI = 2.0 * math.pi


def wrap(x: torch.Tensor) -> torch.Tensor:
    """``x`` into ``[-pi, pi)``: ``y - 2 pi floor(y / 2 pi) - pi``, ``y = x + pi``."""
    y = x + PI
    return y - TWO_PI * torch.floor(y / TWO_PI) - PI


def wrap_columns(s: torch.Tensor, periodic: tuple[int, ...]) -> torch.Tensor:
    """``s`` (..., d) with its ``periodic`` columns wrapped (a copy; ``s`` itself if none)."""
    if not periodic:
        return s
    out = s.clone()
    cols = list(periodic)
    out[..., cols] = wrap(s[..., cols])
    return out


def features(s: torch.Tensor, periodic: tuple[int, ...]) -> torch.Tensor:
    """The members' state input: ``s`` (N, d) with each periodic column ``j`` replaced by
    ``(sin s_j, cos s_j)`` in its place: (N, d + len(periodic)); ``s`` itself if none."""
    if not periodic:
        return s
    parts = []
    for j in range(s.shape[-1]):
        col = s[..., j : j + 1]
        parts += [torch.sin(col), torch.cos(col)] if j in periodic else [col]
    return torch.cat(parts, dim=-1)


def feature_columns(d: int, periodic: tuple[int, ...]) -> list[tuple[int, str]]:
    """What each input column of :func:`features` is: ``(state column, "raw" | "sin" | "cos")``."""
    out = []
    for j in range(d):
        out += [(j, "sin"), (j, "cos")] if j in periodic else [(j, "raw")]
    return out


def wrapped_change(s_t: torch.Tensor, s_tp1: torch.Tensor, periodic: tuple[int, ...]):
    """``s_tp1 - s_t`` with its periodic columns wrapped: the shortest way round."""
    return wrap_columns(s_tp1 - s_t, periodic)


def difference(a: torch.Tensor, b: torch.Tensor, periodic: tuple[int, ...]) -> torch.Tensor:
    """``a - b`` with the periodic columns wrapped (an error of ``2 pi`` is none)."""
    return wrap_columns(a - b, periodic)
