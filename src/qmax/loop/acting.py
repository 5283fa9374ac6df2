"""The states where the policy acts (``policy.acting_states``), labelled with its one-step
improvement, for the distilled policy's fit.

The distilled policy is fitted at the dataset's states, but a working policy spends most of its
steps where the data hardly are: the pendulum's random data hold 29 of their 20,000 states
upright and still, where a working swing-up controller spends most of its episode.
There the classifier is barely constrained, and a policy can settle holding the pendulum still
off the top although its own targets say how to do better. So each iteration ``M`` more states
join the fit:

    s^j = the state after k_j steps of pi_i from the dataset state s_t[n_j] on the model's
          point prediction (k_j uniform in [0, K); a row that terminates keeps the state before)
    a*(s) = argmax_a [ R(s, a, s') + gamma V_MB^{pi_i}(s') ],  s' = M(s, a)   (ties: the lowest)

``n_j`` and ``k_j`` come from a stream of their own (the run seed + :data:`ACTING_STREAM`), the
same every iteration, so only the policy moves the states. ``s'`` is the point prediction (as
for the dataset rows' other actions) and ``V`` the rollout value on the rollout model (as the
rows' targets). ``a*`` is one step of policy improvement on ``pi_i``: where ``pi_i`` is already
greedy on its own values, ``a*(s) = pi_i(s)``. Unlike the dataset rows' targets these labels
keep no running max (the states are new each iteration). Pure functions; the loop calls them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from qmax.loop.rows import probe_transitions
from qmax.method import backends, distill, targets
from qmax.method.rollout import Model, RolloutModel

ACTING_STREAM = 15_485_863  # the acting states' stream: seed + this (apart from the run's)


@dataclass(frozen=True)
class ActingStates:
    """The states where ``pi_i`` acts and their labels ``a*``."""

    states: torch.Tensor  # (M, d) float64
    labels: torch.Tensor  # (M,) int64: the one-step improvement's candidate
    changed: float  # the share of states where a* is not pi_i's own (nearest) candidate


def draws(n_states: int, m: int, horizon: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The start rows ``n_j`` (M distinct dataset rows; all of them where M >= N) and the step
    counts ``k_j`` (uniform in ``[0, horizon)``), from the stream ``seed + ACTING_STREAM``."""
    g = torch.Generator().manual_seed(seed + ACTING_STREAM)
    rows = torch.randperm(n_states, generator=g)[: min(m, n_states)]
    steps = torch.randint(0, horizon, (len(rows),), generator=g)
    return rows, steps


def walk(policy, model: Model, starts: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The state after ``steps[j]`` steps of ``policy`` from ``starts[j]`` on the one-step
    ``model`` ((M, d), (M,) -> (M, d)); a row whose step would end in a terminal state stops
    before it (a policy does not act in a terminal state)."""
    s = starts.clone()
    going = steps > 0
    for t in range(int(steps.max()) if len(steps) else 0):
        rows = torch.nonzero(going & (steps > t)).squeeze(1)
        if len(rows) == 0:
            break
        tr = model(s[rows], policy(s[rows]))
        live = ~tr.terminal_t
        s[rows[live]] = tr.s_tp1[live]
        going[rows[~live]] = False
    return s


def improvement_labels(
    model: RolloutModel, net, states: torch.Tensor, n_actions: int, horizon: int, gamma: float,
    backend: str,
) -> torch.Tensor:  # fmt: skip
    """``a*(s)`` of every state (module docstring): (M, d) -> (M,) int64."""
    tr = probe_transitions(model.mean, states, n_actions)  # every candidate, action-major
    v = backends.next_state_values(model, net, tr, horizon, gamma, backend)
    y = targets.baseline_target(tr.r_t, v, tr.terminal_t, gamma)
    return distill.best_actions(y, n_actions)


def acting_states(
    model: RolloutModel, net, s_t: torch.Tensor, m: int, n_actions: int, horizon: int,
    gamma: float, backend: str, seed: int,
) -> ActingStates:  # fmt: skip
    """``M`` states where ``greedy(net)`` acts, from the dataset's states ``s_t``, and their
    labels (module docstring)."""
    rows, steps = draws(len(s_t), m, horizon, seed)
    states = walk(net.greedy, model.mean, s_t[rows], steps)
    labels = improvement_labels(model, net, states, n_actions, horizon, gamma, backend)
    own = net.nearest(states) if hasattr(net, "nearest") else net.greedy(states)
    return ActingStates(states, labels, float((labels != own).double().mean()))
