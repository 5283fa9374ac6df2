"""The one resume-state type: what continuing a run at an iteration needs, and its serialisation
(plain tensors and numbers, so ``torch.load(weights_only=True)`` reads it back)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from qmax.method.fit import FitResult


@dataclass
class LoopState:
    """What continuing at iteration ``next_iteration`` needs (Adam restarts every fit)."""

    next_iteration: int
    q_flat: torch.Tensor  # parameters of Q_{next_iteration}
    fit: FitResult  # the fit that produced them
    fit_seconds: float
    m_data: torch.Tensor | None  # the mode's running state on the fitted rows (max: m_i)
    m_probe: torch.Tensor | None  # the same on the probe's transitions
    greedy_prev: torch.Tensor | None  # pi_i(s_t) on the dataset, for `greedy_changed`
    generator_state: torch.Tensor = field(repr=False)
    q_b_flat: torch.Tensor | None = None  # fqi.double: parameters of Q^B_{next_iteration}
    boot_flat: torch.Tensor | None = None  # fqi.target_every > 1: the target network Q^-_A
    boot_b_flat: torch.Tensor | None = None  # ... and Q^-_B with fqi.double
    y_prev: torch.Tensor | None = None  # targets.actions=all: the targets Q_{next_iteration} fits
    history: list[torch.Tensor] | None = None  # network.average > 1: the last fitted networks
    model_generator_state: torch.Tensor | None = None  # a learned model's member draws
    policy_flat: torch.Tensor | None = None  # policy.distill: the classifier C_{next_iteration}
    distill: dict | None = (
        None  # policy.distill: its fit (qmax.method.distill.DistillResult's fields)
    )
    distill_seconds: float = 0.0  # ... and its wall seconds
    best_value: float | None = None  # the highest policy_value so far (targets.max=best_policy)
    actor_flat: torch.Tensor | None = None  # policy.actor: the actor u_{next_iteration}
    actor_fit: dict | None = None  # ... and its fit (DistillResult's fields)

    def to_dict(self) -> dict:
        """The state as plain tensors and numbers."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["fit"] = dataclasses.asdict(self.fit)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LoopState:
        """The inverse of :meth:`to_dict`; fields an older state lacks take their defaults."""
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in known}
        kwargs["fit"] = FitResult(**kwargs["fit"])
        kwargs["next_iteration"] = int(kwargs["next_iteration"])
        kwargs["fit_seconds"] = float(kwargs["fit_seconds"])
        return cls(**kwargs)
