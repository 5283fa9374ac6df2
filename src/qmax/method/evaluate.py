"""Policy performance on an environment's equations: success rate and mean episode length.

An episode starts from the environment's reset distribution and runs for up to ``steps`` steps
(no Gymnasium time limit). What success means is the environment's:

* ``survive`` (cart-pole): the policy keeps the system non-terminal for all ``steps`` steps;
* ``goal`` (acrobot, mountain car): the policy reaches the goal (a terminal state) within them;
* ``upright`` (the pendulum): the episode's last ``settle_steps`` states are all settled
  (``Env.settled``: upright and still); it has no terminal state (:func:`settled_episodes`).

A problem known only through Gymnasium (lunar lander) has no equations to run: its episodes run
in Gymnasium itself (:func:`in_gymnasium`), from its own seeded resets, and succeed when their
return reaches the environment's threshold (``return``).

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
    mean_return: float | None = None  # the episodes' mean return (where run in Gymnasium)


def summarise(lengths: torch.Tensor, terminated: torch.Tensor, success: str) -> EvalResult:
    """Success rate and mean length from per-episode lengths (E,) and termination flags (E,)
    (``survive`` or ``goal``: the other kinds are not a matter of termination)."""
    if success not in ("survive", "goal"):
        raise ValueError(f"success {success!r} is not counted from episode lengths")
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


def settled_episodes(
    policy: Policy, model: Model, start_states: torch.Tensor, steps: int, settled, settle_steps: int
) -> EvalResult:
    """Success ``upright``: run ``policy`` from each of ``start_states`` (E, d) for ``steps``
    steps on ``model``; an episode succeeds when its last ``settle_steps`` states (the states
    after steps ``steps - settle_steps + 1 .. steps``) are all ``settled`` (N, d) -> (N,) bool.
    A run of settled states is counted per episode (``streak``: reset to 0 by an unsettled
    state), so success is ``streak >= settle_steps`` at the end. Termination, where the model
    has any, ends nothing (the episode's length is ``steps``)."""
    if steps < settle_steps:
        raise ValueError(f"an upright success needs episodes of at least {settle_steps} steps")
    n = start_states.shape[0]
    streak = torch.zeros(n, dtype=torch.int64)
    s = start_states
    for _ in range(steps):
        s = model(s, policy(s)).s_tp1
        streak = torch.where(settled(s), streak + 1, 0)
    lengths = torch.full((n,), steps, dtype=torch.int64)
    return EvalResult(
        success_rate=float((streak >= settle_steps).double().mean()),
        mean_episode_length=float(steps),
        lengths=lengths,
    )


def in_gymnasium(
    policy: Policy, gym_id: str, seeds: torch.Tensor, steps: int, threshold: float, batch: int = 100
) -> EvalResult:
    """Episodes of ``policy`` in ``gymnasium.make(gym_id)`` itself, one per reset seed of
    ``seeds`` (E,), each of up to ``steps`` steps (the time limit set to ``steps``), ``batch``
    environments in lockstep (the policy called once per step on their observations, as float64
    (B, d)). Success: the episode's return (the sum of Gymnasium's rewards) is at least
    ``threshold``. Deterministic given the seeds (Gymnasium's resets and a deterministic
    policy)."""
    import gymnasium  # only here: a problem without equations is run where it lives
    import numpy as np

    n = int(seeds.numel())
    lengths = torch.zeros(n, dtype=torch.int64)
    returns = torch.zeros(n, dtype=torch.float64)
    for lo in range(0, n, batch):
        idx = list(range(lo, min(lo + batch, n)))
        gyms = [gymnasium.make(gym_id, max_episode_steps=steps) for _ in idx]
        obs = np.stack([g.reset(seed=int(seeds[k]))[0] for g, k in zip(gyms, idx, strict=True)])
        alive = list(range(len(idx)))
        while alive:
            a = policy(torch.from_numpy(obs[alive].astype(np.float64)))
            still = []
            for j, action in zip(alive, a.tolist(), strict=True):
                o, r, terminated, truncated, _ = gyms[j].step(int(action))
                obs[j] = o
                returns[idx[j]] += float(r)
                lengths[idx[j]] += 1
                if not (terminated or truncated):
                    still.append(j)
            alive = still
        for g in gyms:
            g.close()
    return EvalResult(
        success_rate=float((returns >= threshold).double().mean()),
        mean_episode_length=float(lengths.double().mean()),
        lengths=lengths,
        mean_return=float(returns.mean()),
    )
