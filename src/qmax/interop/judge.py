"""The offline judge: the paper's metric for any policy, on a learned model of its data.

qmax picks its own iterations by ``policy_value`` (Eq. 4 from each logged ``s_tp1`` on the
model, averaged over the dataset) without a simulator. The same number can score any policy
that maps states to actions, such as another library's checkpoints
(:mod:`qmax.interop.peers`)::

    policy_value(pi) = mean_t (r_t + gamma V_MB^pi(s_tp1))      (terminal rows: r_t)
    V_MB^pi(s)      = sum_{k<K} gamma^k R(s_k, pi(s_k), s_{k+1}),  s_0 = s, on the model

with the model, the horizon ``K`` and the discount of a qmax run's config, so that a peer's
checkpoints and qmax's iterations on the same data are compared on one scale; and
``model_survival``: the share of the data's episode starts from which ``pi`` succeeds on the
model's point prediction within ``eval.steps`` steps by the environment's criterion (None where
success is a return in Gymnasium: no state criterion to count). Both on the torch path (any
callable policy; the compiled kernels take a qmax network only).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from qmax.data import Transitions, episode_starts
from qmax.envs import Env
from qmax.method import targets
from qmax.method.evaluate import episode_lengths, summarise

Policy = Callable[[torch.Tensor], torch.Tensor]  # states (B, d) float64 -> actions (B,) int64


@dataclass(frozen=True)
class Judged:
    """The offline metrics of one policy."""

    policy_value: float
    model_survival: float | None  # None where the success criterion is not a state's


def next_state_values(model, policy: Policy, data: Transitions, horizon: int, gamma: float):
    """``V_MB^pi(s_tp1)`` on the non-terminal rows of ``data``, 0 on the terminal ones: (N,)."""
    v = torch.zeros(len(data), dtype=torch.float64)
    live = ~data.terminal_t
    v[live] = model.rollout_values(policy, data.s_tp1[live], horizon, gamma)
    return v


def judge(
    policy: Policy, model, data: Transitions, env: Env, horizon: int, gamma: float, steps: int
) -> Judged:
    """``policy_value`` and ``model_survival`` of ``policy`` on ``model`` (see the module
    docstring): horizon ``horizon`` and discount ``gamma`` for the first, ``steps`` steps from
    the data's episode starts for the second."""
    v = next_state_values(model, policy, data, horizon, gamma)
    value = targets.policy_value(data.r_t, v, data.terminal_t, gamma)
    survival = None
    if env.success in ("survive", "goal"):
        starts = data.s_t[episode_starts(data)]
        lengths, ended = episode_lengths(policy, model.mean, starts, steps)
        survival = summarise(lengths, ended, env.success).success_rate
    return Judged(policy_value=value, model_survival=survival)
