"""Q-value targets of the three modes (the paper's Eq. 2, 5 and 6). Pure and batched.

For every transition ``(s_t, a_t, r_t, s_tp1, terminal_t)``, with ``v_i = V_MB^{pi_i}(s_tp1)``:

* ``baseline`` (Eq. 5): ``y_i = r_t + gamma v_i``
* ``max`` (Eq. 6): ``m_i = max(m_{i-1}, v_i)`` point-wise, ``y_i = r_t + gamma m_i``
* ``fqi`` (Eq. 2): ``y_i = r_t + gamma max_a Q_i(s_tp1, a)``

and ``y_i = r_t`` for terminal transitions in every mode.
"""

from __future__ import annotations

import torch

MODES = ("baseline", "max", "fqi")


def bootstrap(
    r_t: torch.Tensor, value_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``r_t + gamma * value_tp1``, and ``r_t`` where ``terminal_t``. All (N,)."""
    return torch.where(terminal_t, r_t, r_t + gamma * value_tp1.to(r_t.dtype))


def baseline_target(
    r_t: torch.Tensor, v_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 5: ``y_i = r_t + gamma v_i`` (``r_t`` if terminal)."""
    return bootstrap(r_t, v_tp1, terminal_t, gamma)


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


def fqi_target(
    r_t: torch.Tensor, max_q_tp1: torch.Tensor, terminal_t: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Eq. 2: ``y_i = r_t + gamma max_a Q_i(s_tp1, a)`` (``r_t`` if terminal)."""
    return bootstrap(r_t, max_q_tp1, terminal_t, gamma)
