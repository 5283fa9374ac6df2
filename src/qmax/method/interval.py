"""The greedy action over an interval: ``max_{a in [low, high]} Q(s, a)`` for a 1-D box action.

Pure and batched over states; deterministic (no randomness, ties to the lowest action). With
``W = high - low``, ``G`` grid points, ``P`` points per refinement round and ``R`` rounds:

1. Grid: ``a_j = low + W j / (G - 1)``, ``j = 0 .. G - 1`` (``a_0 = low``, ``a_{G-1} = high``
   exactly); ``j* = argmax_j Q(s, a_j)``, the lowest ``j`` among equal values (ties go to the
   lowest action). The incumbent is ``(a_j*, Q(s, a_j*))``.
2. Refinement, ``R`` rounds: the bracket ``[lo, hi]`` is the last points' argmax's neighbours
   (``[a_{j*-1}, a_{j*+1}]``, cut at the interval's ends); evaluate ``b_k = lo + (hi - lo) k /
   (P - 1)``, ``k = 0 .. P - 1``, take the lowest ``k*`` of the largest value, and replace the
   incumbent where ``Q(s, b_k*)`` is larger, or equal at a lower action; the next bracket is
   ``[b_{k*-1}, b_{k*+1}]``.

So the action returned is the lowest evaluated action of the largest evaluated value (ties go to
the lowest action throughout: a constant ``Q`` gives ``low``, a plateau its lower edge to the
accuracy below).

Every candidate lies in ``[low, high]``, and the value returned is the largest evaluated, so never
below the grid's best. The grid finds the global maximum at resolution ``W / (G - 1)``; the
rounds are a local search: if ``Q(s, .)`` is unimodal on the bracket, its maximiser stays in
every next bracket (the neighbours of a discrete argmax of a unimodal function enclose its
maximiser), so after ``R`` rounds the action is within the last spacing
``h_R = W / (G - 1) (2 / (P - 1))^R`` of it. The defaults (``G = 21``, ``P = 11``, ``R = 4``: 65
evaluations in 5 calls of ``q``) give ``h_R = 8e-5 W``; measured on concave quadratics with the
optimum inside (tests/test_interval.py), the action error is at most ``h_R / 2 = 4e-5 W`` (the
nearest point of the last round) and an optimum at or beyond an end is returned as that end
exactly. A maximum narrower than the grid's spacing, between grid points, can be missed.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

GRID = 21  # grid points over [low, high], both ends included
POINTS = 11  # points per refinement round, both ends of the bracket included
REFINE = 4  # refinement rounds: final spacing W / (GRID - 1) (2 / (POINTS - 1))^REFINE = 8e-5 W


def spacing(low: float, high: float, grid: int = GRID, refine: int = REFINE, points: int = POINTS):
    """The last spacing ``h_R = (high - low) / (grid - 1) (2 / (points - 1))^refine``: the action
    error bound of :func:`greedy` where ``Q(s, .)`` is unimodal on the grid's bracket."""
    return (high - low) / (grid - 1) * (2 / (points - 1)) ** refine


def _candidates(lo: torch.Tensor, hi: torch.Tensor, m: int, low: float, high: float):
    """``m`` evenly spaced points of each ``[lo_i, hi_i]``, both ends exact, inside
    ``[low, high]``: (N, m)."""
    t = torch.linspace(0.0, 1.0, m, dtype=lo.dtype, device=lo.device)
    b = lo[:, None] + (hi - lo)[:, None] * t
    b[:, 0], b[:, -1] = lo, hi
    return b.clamp(low, high)


def _argmax(values: torch.Tensor, actions: torch.Tensor):
    """Per row, the lowest index of the largest value, its action and value: three (N,)."""
    k = torch.argmax(values, dim=1)  # the first maximal index
    rows = torch.arange(len(values), device=values.device)
    return k, actions[rows, k], values[rows, k]


def greedy(
    q: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    states: torch.Tensor,
    low: float,
    high: float,
    grid: int = GRID,
    refine: int = REFINE,
    points: int = POINTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``argmax`` and ``max`` of ``q(s, a)`` over ``a in [low, high]`` for each state (module
    docstring: a grid of ``grid`` points, then ``refine`` rounds of ``points`` in the bracket of
    the best point's neighbours).

    q: ``q(states (N, d), actions (N, M)) -> (N, M)`` values; states: (N, d). Returns
    ``(actions (N,), values (N,))``, actions float64 in ``[low, high]``.
    """
    if not low < high:
        raise ValueError(f"the interval needs low < high, got [{low}, {high}]")
    if grid < 2 or points < 3 or refine < 0:
        raise ValueError(
            f"need grid >= 2, points >= 3, refine >= 0; got {grid}, {points}, {refine}"
        )
    n = states.shape[0]
    a = torch.linspace(low, high, grid, dtype=torch.float64, device=states.device)
    a[0], a[-1] = low, high
    a = a.expand(n, grid).contiguous()
    j, best_a, best_v = _argmax(q(states, a), a)  # (N,) each
    rows = torch.arange(n, device=states.device)
    lo, hi = a[rows, (j - 1).clamp(min=0)], a[rows, (j + 1).clamp(max=grid - 1)]
    for _ in range(refine):
        b = _candidates(lo, hi, points, low, high)  # (N, P)
        k, b_best, v_best = _argmax(q(states, b), b)
        better = (v_best > best_v) | ((v_best == best_v) & (b_best < best_a))  # ties: lowest
        best_a = torch.where(better, b_best, best_a)
        best_v = torch.where(better, v_best, best_v)
        lo, hi = b[rows, (k - 1).clamp(min=0)], b[rows, (k + 1).clamp(max=points - 1)]
    return best_a, best_v
