"""The target modes as a table: one entry per mode, so the loop has no branch on a mode's name.

With ``v_i = V_MB^{pi_i}(s_tp1)`` (Eq. 4) on every fitted row and ``y_i = r_t`` on terminal rows
in every mode:

* ``baseline`` (Eq. 5): ``y_i = r_t + gamma v_i``
* ``max`` (Eq. 6): ``m_i = max(m_{i-1}, v_i)`` point-wise, ``y_i = r_t + gamma m_i``
* ``fqi`` (Eq. 2): ``y_i = r_t + gamma max_a Q^-(s_tp1, a)`` with the remedies of the ``fqi``
  node (clipped double Q, clipping, a target network, a running max; :mod:`qmax.method.targets`)

An entry says how the mode turns rollout values into targets and what it needs:

* ``targets(rows, v, running, boot, gamma) -> (y, running)``: the targets of the rows and the
  mode's running state (``None`` before iteration 0, and for modes that keep none);
* ``probe_every_iteration``: whether Figure 1's probe targets are needed at every iteration (a
  running state needs them; otherwise only at the iterations Figure 1 draws);
* ``probe_rollouts``: whether the probe's targets need rollout values;
* ``floor(running, keep)``: the value below which a row's rollout value is not needed (rows may
  then stop early and return ``-inf``), or ``None``; ``keep``: rows whose own value is needed;
* ``takes_improved``: ``targets`` also takes ``improved=`` (whether ``pi_i`` has the highest
  ``policy_value`` so far; max mode's ``best_policy`` rule).

Max mode's other rules (``targets.max``: window, decayed, best_policy) are its entry with
:func:`rule_targets` (:func:`get`).

Adding a mode: its name in :data:`qmax.choices.MODES`, an entry here, ``conf/mode/<name>.yaml``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from qmax.choices import MAX_RULES
from qmax.data import Transitions
from qmax.loop.settings import MaxRuleSettings
from qmax.method import targets
from qmax.method.networks import QNetwork

Tensor = torch.Tensor


@dataclass(frozen=True)
class Bootstrap:
    """What bootstrapped targets use at one iteration: the networks ``Q^-`` (``b`` only with
    ``fqi.double``) and the remedies of the ``fqi`` node."""

    a: QNetwork
    b: QNetwork | None
    clip: tuple[float, float] | None  # (low, high) with fqi.clip
    running_max: bool


def baseline_targets(
    tr: Transitions, v: Tensor, running: Tensor | None, boot: Bootstrap, gamma: float
) -> tuple[Tensor, None]:
    """Eq. 5: ``y_i = r_t + gamma v_i``; no running state."""
    return targets.baseline_target(tr.r_t, v, tr.terminal_t, gamma), None


def max_targets(
    tr: Transitions, v: Tensor, running: Tensor | None, boot: Bootstrap, gamma: float
) -> tuple[Tensor, Tensor]:
    """Eq. 6: ``m_i = max(m_{i-1}, v_i)``, ``y_i = r_t + gamma m_i``; the running state is ``m_i``."""
    return targets.max_target(tr.r_t, v, running, tr.terminal_t, gamma)


def rule_targets(
    tr: Transitions,
    v: Tensor,
    running: Tensor | None,
    boot: Bootstrap,
    gamma: float,
    *,
    rule: MaxRuleSettings,
    improved: bool,
) -> tuple[Tensor, Tensor]:
    """Max mode under the rule ``targets.max`` (:mod:`qmax.method.targets`): ``y_i = r_t + gamma m_i``
    with ``m_i`` the rule's combination of the rollout values. The running state: ``m_i``
    (decayed), the best policy's values (best_policy: ``improved`` says whether ``pi_i`` is that
    policy now), or the last values kept, (k, N) oldest first (window)."""
    if rule.name == "window":
        m, kept = targets.window_max(running, v, rule.window)
    elif rule.name == "decayed":
        m = kept = targets.decayed_max(running, v, rule.decay)
    elif rule.name == "best_policy":
        m = kept = targets.best_policy_values(running, v, improved)
    else:
        raise ValueError(f"targets.max must be one of {MAX_RULES}, got {rule.name!r}")
    return targets.bootstrap(tr.r_t, m, tr.terminal_t, gamma), kept


def fqi_targets(
    tr: Transitions, v: Tensor | None, running: Tensor | None, boot: Bootstrap, gamma: float
) -> tuple[Tensor, Tensor | None]:
    """Eq. 2: ``y_i = r_t + gamma max_a Q^-(s_tp1, a)`` (clipped double Q with ``boot.b``), then
    clipped (``boot.clip``) and kept as a running max (``boot.running_max``: the running state)."""
    q_a = boot.a.q_values(tr.s_tp1).double()  # (N, A)
    if boot.b is None:
        value = q_a.amax(dim=1)  # max_a Q^-(s_tp1, a)
    else:
        value = targets.double_q_value(q_a, boot.b.q_values(tr.s_tp1).double())
    y = targets.fqi_target(tr.r_t, value, tr.terminal_t, gamma)
    if boot.clip is not None:
        y = targets.clip_targets(y, tr.terminal_t, *boot.clip)
    if boot.running_max:
        y = targets.running_max(running, y)
        return y, y
    return y, None


def no_floor(running: Tensor | None, keep: Tensor | None = None) -> None:
    """Every row's rollout value is needed."""
    return None


def max_floor(running: Tensor | None, keep: Tensor | None = None) -> Tensor | None:
    """Max mode needs no rollout value below the running max ``m_{i-1}`` (None before the first
    iteration): ``max(m_{i-1}, v) = m_{i-1}`` there. ``-inf`` at the rows ``keep`` whose own value
    is needed (the logged rows of all-action targets: ``policy_value``)."""
    if running is None:
        return None
    if keep is None:
        return running
    floor = running.clone()
    floor[keep] = -math.inf
    return floor


@dataclass(frozen=True)
class Mode:
    """One target mode (see the module docstring)."""

    targets: Callable[..., tuple[Tensor, Tensor | None]]
    probe_every_iteration: bool
    probe_rollouts: bool
    floor: Callable[[Tensor | None, Tensor | None], Tensor | None] = no_floor
    # whether ``targets`` takes ``improved=`` (pi_i has the highest policy_value so far)
    takes_improved: bool = False


MODES: dict[str, Mode] = {
    "baseline": Mode(baseline_targets, probe_every_iteration=False, probe_rollouts=True),
    "max": Mode(max_targets, probe_every_iteration=True, probe_rollouts=True, floor=max_floor),
    # the probe's fqi targets bootstrap from Q (no rollouts), so every iteration costs little
    "fqi": Mode(fqi_targets, probe_every_iteration=True, probe_rollouts=False),
}


def get(name: str, rule: MaxRuleSettings | None = None) -> Mode:
    """The mode called ``name``, or a ValueError naming the known ones. Max mode with a rule
    other than ``pointwise`` (``targets.max``): its entry with the rule's targets; the rules need
    every row's own value (a row's value may become the max when older ones expire, or be kept
    as the best policy's), so their rollouts never stop at a floor."""
    try:
        mode = MODES[name]
    except KeyError:
        raise ValueError(f"mode must be one of {tuple(MODES)}, got {name!r}") from None
    if rule is None or rule.name == "pointwise":
        return mode
    if name != "max":
        raise ValueError(f"targets.max={rule.name} applies to mode=max only, not {name!r}")
    if rule.name not in MAX_RULES:
        raise ValueError(f"targets.max must be one of {MAX_RULES}, got {rule.name!r}")
    return dataclasses.replace(
        mode,
        targets=functools.partial(rule_targets, rule=rule),
        floor=no_floor,
        takes_improved=True,
    )
