"""Policy performance on an environment's equations: success rate and mean episode length.

An episode starts from the environment's reset distribution and runs for up to ``steps`` steps
(no Gymnasium time limit). What success means is the environment's:

* ``survive`` (cart-pole): the policy keeps the system non-terminal for all ``steps`` steps;
* ``goal`` (acrobot, mountain car): the policy reaches the goal (a terminal state) within them.

All episodes run as one batch; episodes that ended are dropped from it, and the loop stops when
none is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from qmax.method.rollout import Model, Policy


@dataclass(frozen=True)
class EvalResult:
    success_rate: float  # fraction of successful episodes
    mean_episode_length: float  # mean number of steps until termination, capped at `steps`
    lengths: torch.Tensor  # (episodes,) int64


def summarise(lengths: torch.Tensor, terminated: torch.Tensor, success: str) -> EvalResult:
    """Success rate and mean length from per-episode lengths (E,) and termination flags (E,)."""
    ok = terminated if success == "goal" else ~terminated
    return EvalResult(
        success_rate=float(ok.double().mean()),
        mean_episode_length=float(lengths.double().mean()),
        lengths=lengths,
    )


def episode_lengths(
    policy: Policy, model: Model, start_states: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run ``policy`` from each of ``start_states`` (E, d) for up to ``steps`` steps on ``model``.

    Returns each episode's length, the terminal step included (``steps`` if it never
    terminated), and whether it terminated: (E,) int64, (E,) bool.
    """
    n = start_states.shape[0]
    lengths = torch.full((n,), steps, dtype=torch.int64)
    alive = torch.arange(n)
    s = start_states
    for t in range(1, steps + 1):
        done = model(s, policy(s))
        ended = done.terminal_t
        if bool(ended.any()):
            lengths[alive[ended]] = t
            keep = ~ended
            alive, s = alive[keep], done.s_tp1[keep]
            if alive.numel() == 0:
                break
        else:
            s = done.s_tp1
    terminated = torch.ones(n, dtype=torch.bool)
    terminated[alive] = False  # never terminated (an episode ending at step `steps` did)
    return lengths, terminated


def evaluate(
    policy: Policy, model: Model, start_states: torch.Tensor, steps: int, *, success: str
) -> EvalResult:
    """Success rate and mean episode length of ``policy`` (see the module docstring)."""
    return summarise(*episode_lengths(policy, model, start_states, steps), success)
