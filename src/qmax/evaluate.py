"""Policy performance on the true cart-pole: success rate and mean episode length.

An episode starts from CartPole-v1's reset distribution and succeeds when the policy keeps the
cart-pole non-terminal for ``steps`` steps (no 500-step time limit). All episodes run as one
batch; episodes that ended are dropped from it, and the loop stops when none is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from qmax.rollout import Model, Policy


@dataclass(frozen=True)
class EvalResult:
    success_rate: float  # fraction of episodes non-terminal for all `steps` steps
    mean_episode_length: float  # mean number of steps until termination, capped at `steps`
    lengths: torch.Tensor  # (episodes,) int64


def evaluate(policy: Policy, model: Model, start_states: torch.Tensor, steps: int) -> EvalResult:
    """Run ``policy`` from each of ``start_states`` (E, 4) for up to ``steps`` steps on ``model``.

    An episode's length is the number of steps taken, the terminal one included; it succeeds
    when no step of ``steps`` reaches a terminal state.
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
    success = torch.zeros(n, dtype=torch.bool)
    success[alive] = True  # never terminated (an episode ending at step `steps` has failed)
    return EvalResult(
        success_rate=float(success.double().mean()),
        mean_episode_length=float(lengths.double().mean()),
        lengths=lengths,
    )
