"""Q-value targets of the three modes (the paper's Eq. 2, 5 and 6). Pure and batched.

For every transition ``(s_t, a_t, r_t, s_tp1, terminal_t)``, with ``v_i = V_MB^{pi_i}(s_tp1)``:

* ``baseline`` (Eq. 5): ``y_i = r_t + gamma v_i``
* ``max`` (Eq. 6): ``m_i = max(m_{i-1}, v_i)`` point-wise, ``y_i = r_t + gamma m_i``
* ``fqi`` (Eq. 2): ``y_i = r_t + gamma max_a Q_i(s_tp1, a)``

and ``y_i = r_t`` for terminal transitions in every mode.

Max mode's rules (``targets.max``) for ``m_i``, all point-wise, ``m_0 = v_0``:

* ``pointwise`` (Eq. 6, the paper): ``m_i = max(m_{i-1}, v_i)`` (:func:`running_max`);
* ``window``: ``m_i = max(v_{i-n+1}, ..., v_i)``, the last ``n`` iterations only
  (:func:`window_max`; ``n >= i + 1``: the point-wise max, exactly);
* ``decayed``: ``m_i = v_i + lambda max(m_{i-1} - v_i, 0)`` (:func:`decayed_max`): the excess of
  the running max over the current policy's value shrinks by ``lambda`` per iteration unless a
  policy earns it again (``lambda = 0``: baseline targets; ``lambda -> 1``: the point-wise max);
* ``best_policy``: ``m_i = v_b`` with ``b`` the iteration of the highest ``policy_value`` so far
  (ties to the earliest; :func:`best_policy_values`): one policy's own values.

The remedies of bootstrapped targets (``mode=fqi``, the ``fqi`` config node), with ``Q^-`` the
network that bootstraps (``Q_i``, or a delayed copy: :func:`target_network_due`):

* clipped double Q: ``y = r_t + gamma min_k Q^-_k(s_tp1, argmax_a Q^-_A(s_tp1, a))`` over the two
  networks ``k in {A, B}`` (:func:`double_q_value`);
* clip: ``y`` in ``[min(r_min, 0) / (1 - gamma), max(r_max, 0) / (1 - gamma)]`` from the
  dataset's rewards (:func:`clip_bounds`, :func:`clip_targets`; terminal targets stay ``r_t``);
* running max: ``y_i = max(y_{i-1}, y)`` point-wise (:func:`running_max`);
* CQL is a term of the fit's loss (:mod:`qmax.method.fit`), not of the targets.
"""

from __future__ import annotations

import math

import torch

MODES = ("baseline", "max", "fqi")


def bootstrap(
    r_t: torch.Tensor, value_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``r_t + gamma * value_tp1``, and ``r_t`` where ``terminal_t``. All (N,)."""
    return torch.where(terminal_t, r_t, r_t + gamma * value_tp1.to(r_t.dtype))


def policy_value(
    r_t: torch.Tensor, v_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> float:
    """``policy_value = mean_t (r_t + gamma v_tp1)`` (``r_t`` where terminal): the mean rollout
    value of the policy whose next-state values are ``v_tp1`` (N,), over the transitions."""
    return float(bootstrap(r_t, v_tp1, terminal_t, gamma).mean())


def baseline_target(
    r_t: torch.Tensor, v_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 5: ``y_i = r_t + gamma v_i`` (``r_t`` if terminal)."""
    return bootstrap(r_t, v_tp1, terminal_t, gamma)


def logged_returns(
    r_t: torch.Tensor,
    terminal_t: torch.Tensor,
    episode_start: torch.Tensor,
    horizon: int,
    gamma: float,
    r_low: float,
) -> torch.Tensor:
    """A lower bound of ``V*_K(s_tp1)``, the optimal ``K``-step value of each transition's next
    state, from the data's own continuation (its logged episode after ``t``): (N,) float64.

    With the ``L = min(K, n)`` logged rewards after ``t`` (``n`` rows follow ``t`` in its
    episode): ``G_t = sum_{k<L} gamma^k r_{t+1+k}``, summed as the rollouts sum (``G += g r``,
    ``g *= gamma``). That is the exact ``K``-step return of the logged actions where ``L = K``
    or the episode ended by termination within them (termination is absorbing: nothing after
    it); where it was cut sooner (a time limit, the data's end: not a terminal) the unseen
    steps are bounded below by ``min(r_low, 0)`` each (the worst tail: ``r_low`` every step, or
    termination and 0), ``G_t + sum_{k=L}^{K-1} gamma^k min(r_low, 0)``. In a deterministic
    problem a realised return of any action sequence is at most the optimal value, so ``G_t <=
    V*_K(s_tp1)``. ``-inf`` where nothing is known (a terminal row, the last row of a cut
    episode). On a learned model the bound is of the true value, not of the model's.
    """
    n = r_t.shape[0]
    idx = torch.arange(n)
    starts = torch.nonzero(episode_start).flatten()
    ends = torch.cat((starts[1:], torch.tensor([n])))
    end = ends[torch.searchsorted(starts, idx, right=True) - 1]  # each row's episode end
    avail = end - (idx + 1)  # logged rows after t in its episode
    steps = avail.clamp(max=horizon)
    ended = terminal_t[(end - 1).clamp(min=0)] & (avail <= horizon)  # its termination seen
    low = min(float(r_low), 0.0)
    g_all = torch.zeros(n, dtype=torch.float64)
    discount = 1.0
    for k in range(horizon):
        seen = k < steps
        if not bool(seen.any()) and (bool(ended.all()) or low == 0.0):
            break
        r = torch.where(seen, r_t[(idx + 1 + k).clamp(max=n - 1)], 0.0)
        r = torch.where(~seen & ~ended, low, r)  # an unseen step of a cut episode: its worst
        g_all = g_all + discount * r
        discount *= gamma
    known = ~terminal_t & (avail > 0)
    return torch.where(known, g_all, -math.inf)


def running_max(m_prev: torch.Tensor | None, v_tp1: torch.Tensor) -> torch.Tensor:
    """``m_i = max(m_{i-1}, v_i)`` point-wise; ``m_0 = v_0`` (``m_prev`` None)."""
    return v_tp1.clone() if m_prev is None else torch.maximum(m_prev, v_tp1)


def max_target(
    r_t: torch.Tensor,
    v_tp1: torch.Tensor,
    m_prev: torch.Tensor | None,
    terminal_t: torch.Tensor,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6: ``m_i = max(m_{i-1}, v_i)``, ``y_i = r_t + gamma m_i`` (``r_t`` if terminal).

    Returns ``(y_i, m_i)``; the caller keeps ``m_i`` for the next iteration.
    """
    m = running_max(m_prev, v_tp1)
    return bootstrap(r_t, m, terminal_t, gamma), m


def window_max(
    history: torch.Tensor | None, v_tp1: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``m_i = max(v_{i-n+1}, ..., v_i)`` point-wise. ``history``: the earlier values kept (k, N),
    oldest first (None before the first iteration). Returns ``(m_i, history')`` with
    ``history'`` the last ``min(k + 1, n)`` values (the caller keeps it)."""
    if n < 1:
        raise ValueError(f"the window must be >= 1 iteration, got {n}")
    new = v_tp1.unsqueeze(0)  # (1, N)
    if history is None or n == 1:
        kept = new.clone()
    else:
        kept = torch.cat((history[-(n - 1) :], new))  # (min(k + 1, n), N)
    return kept.amax(dim=0), kept


def decayed_max(m_prev: torch.Tensor | None, v_tp1: torch.Tensor, decay: float) -> torch.Tensor:
    """``m_i = v_i + decay max(m_{i-1} - v_i, 0)`` point-wise; ``m_0 = v_0`` (``m_prev`` None).
    ``v_i <= m_i <= max(m_{i-1}, v_i)``: never below the current policy's value, never above the
    point-wise max."""
    if not 0 <= decay < 1:
        raise ValueError(f"decay must be in [0, 1), got {decay}")
    if m_prev is None:
        return v_tp1.clone()
    return v_tp1 + decay * (m_prev - v_tp1).clamp(min=0)


def best_policy_values(
    v_best: torch.Tensor | None, v_tp1: torch.Tensor, improved: bool
) -> torch.Tensor:
    """``m_i = v_i`` when ``pi_i``'s ``policy_value`` is the highest so far (``improved``; the
    first iteration always is), else the best policy's values ``v_best`` unchanged."""
    return v_tp1.clone() if improved or v_best is None else v_best


def fqi_target(
    r_t: torch.Tensor, max_q_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 2: ``y_i = r_t + gamma max_a Q_i(s_tp1, a)`` (``r_t`` if terminal)."""
    return bootstrap(r_t, max_q_tp1, terminal_t, gamma)


def double_q_value(q_a: torch.Tensor, q_b: torch.Tensor) -> torch.Tensor:
    """Clipped double Q: ``min(Q_A(s, a*), Q_B(s, a*))`` with ``a* = argmax_a Q_A(s, a)`` (ties to
    the lowest action). q_a, q_b: (N, A) Q-values of the next states. Returns (N,)."""
    a_star = q_a.argmax(dim=1, keepdim=True)  # (N, 1)
    return torch.minimum(q_a.gather(1, a_star), q_b.gather(1, a_star)).squeeze(1)


def clip_bounds(r_t: torch.Tensor, gamma: float) -> tuple[float, float]:
    """``[min(r_min, 0) / (1 - gamma), max(r_max, 0) / (1 - gamma)]`` from the rewards ``r_t``.

    ``r_min / (1 - gamma)`` is the return of an endless run of the smallest reward; termination is
    absorbing (every reward after it is 0), so a return is a discounted sum of rewards and then
    zeros, and 0 belongs to the range: with only positive rewards (cart-pole) the lower bound is
    0, not ``r_min / (1 - gamma)`` (which would lift the targets of states about to fail).
    ``gamma = 1``: unbounded.
    """
    if gamma >= 1.0:
        return -float("inf"), float("inf")
    low, high = min(float(r_t.min()), 0.0), max(float(r_t.max()), 0.0)
    return low / (1.0 - gamma), high / (1.0 - gamma)


def clip_targets(
    y: torch.Tensor, terminal_t: torch.Tensor, low: float, high: float
) -> torch.Tensor:
    """``y`` clipped to ``[low, high]`` on the non-terminal rows (a terminal target is ``r_t``,
    which the bounds need not contain when all rewards share a sign). All (N,)."""
    return torch.where(terminal_t, y, y.clamp(low, high))


def target_network_due(iteration: int, every: int) -> bool:
    """Whether ``Q^-`` is refreshed to ``Q_i`` at iteration ``i``: ``i % every == 0`` (every = 1:
    every iteration, i.e. plain fqi; every = n: a target network held for n iterations)."""
    return iteration % every == 0
