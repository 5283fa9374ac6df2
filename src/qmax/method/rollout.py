"""Model-based rollout values of a policy (the paper's Eq. 4).

``V_MB^pi(s) = sum_{k=0}^{K-1} gamma^k R(s_k, pi(s_k), s_{k+1})``, ``s_0 = s``,
``s_{k+1} = M(s_k, pi(s_k))``. Termination is absorbing: the reward of the transition into a
terminal state counts, every reward after it is 0. The model is any callable
``model(s_t, a_t) -> Transition`` (true equations or a learned model); this module does not know
which.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch


@dataclass(frozen=True)
class Transition:
    """What a transition model returns for a batch of ``(s_t, a_t)``."""

    s_tp1: torch.Tensor  # (N, d) float64
    r_t: torch.Tensor  # (N,) float64, reward of the transition
    terminal_t: torch.Tensor  # (N,) bool, s_tp1 is terminal


Policy = Callable[[torch.Tensor], torch.Tensor]  # (N, d) float64 -> (N,) int64
Model = Callable[[torch.Tensor, torch.Tensor], Transition]  # one step: (s_t, a_t) -> Transition


class RolloutModel(Protocol):
    """What the loop needs of a rollout model (:class:`qmax.models.EquationsModel`,
    :class:`qmax.models.learned.LearnedModel`): a one-step model that declares what it supports."""

    name: str  # "equations" | "learned"
    kernels: bool  # whether its rollouts run compiled (qmax.method.backends): compiled_rollouts
    episode_kernels: (
        bool  # whether its episodes run compiled (qmax.method.backends): compiled_episodes
    )
    generator: torch.Generator | None  # its own random stream (saved with the resume state)
    deterministic: bool  # the same policy from the same states gives the same numbers (no draws)

    def __call__(self, s_t: torch.Tensor, a_t: torch.Tensor) -> Transition: ...

    @property
    def mean(self) -> Model:
        """Its point prediction (one step, no draws)."""
        ...

    def rollout_values(
        self, policy: Policy, s_0: torch.Tensor, horizon: int, gamma: float
    ) -> torch.Tensor:
        """``V_MB^pi(s_0)`` on this model: (N, d) -> (N,) float64."""
        ...

    def compiled_rollouts(self, net, s_0: torch.Tensor, horizon: int, gamma: float, floor=None):
        """``V_MB^{greedy(net)}(s_0)`` in its compiled kernel (where ``kernels``): (N,) float64."""
        ...

    def compiled_episodes(self, net, starts: torch.Tensor, steps: int):
        """Episode lengths and termination flags of ``greedy(net)`` from ``starts`` in its
        compiled kernel (where ``episode_kernels``): (E,) int64, (E,) bool; on a model with
        draws, the episodes of its point prediction (``mean``)."""
        ...

    def quality_metrics(self, data) -> dict[str, float]:
        """Once-per-run metrics of the model (logged at step 0)."""
        ...

    def iteration_metrics(self, net, data, policy_value, horizon, gamma, backend) -> dict:
        """Per-iteration metrics of the model about ``greedy(net)``."""
        ...


class UniformPolicy:
    """Uniformly random actions: ``greedy(s)`` draws one of ``n_actions`` for every row, each call
    afresh from ``generator`` (a rollout's draws follow its live rows, so the same stream gives the
    same values). As a rollout policy (:func:`qmax.method.backends.rollout_values`, the torch
    path) its values are one realised return per row: on a deterministic model a lower bound of
    the optimal value."""

    def __init__(self, n_actions: int, generator: torch.Generator):
        self.n_actions, self.generator = int(n_actions), generator

    def greedy(self, s: torch.Tensor) -> torch.Tensor:
        return torch.randint(self.n_actions, (s.shape[0],), generator=self.generator)


def rollout_values(
    model: Model, policy: Policy, s_0: torch.Tensor, horizon: int, gamma: float
) -> torch.Tensor:
    """``V_MB^pi(s_0)`` for every row of ``s_0`` (N, d) float64 -> (N,) float64.

    Rows that reached a terminal state are dropped from the batch, so they cost no more work.
    """
    return rollout_values_of(lambda s: model(s, policy(s)), s_0, horizon, gamma)


def rollout_values_of(
    step: Callable[[torch.Tensor], Transition], s_0: torch.Tensor, horizon: int, gamma: float
) -> torch.Tensor:
    """:func:`rollout_values` with the policy's step ``step(s_k) = M(s_k, pi(s_k))`` given:
    ``V = sum_k gamma^k r_k`` up to the first terminal ``s_{k+1}`` or ``horizon`` steps; the live
    rows step together (``step`` sees only them, in order)."""
    value = torch.zeros(s_0.shape[0], dtype=torch.float64)
    alive = torch.arange(s_0.shape[0])  # rows of `value` still running
    s = s_0
    discount = 1.0
    for _ in range(horizon):
        if alive.numel() == 0:
            break
        tr = step(s)
        value.index_add_(0, alive, tr.r_t, alpha=discount)
        discount *= gamma
        keep = ~tr.terminal_t
        if bool(keep.all()):
            s = tr.s_tp1
        else:
            alive, s = alive[keep], tr.s_tp1[keep]
    return value
