"""How often random actions reach the continuous car's goal from the states of its random data
(20,000 transitions, seed 0, as ``dataset=random seed=0``), on the equations, within 999 steps:
uniformly random candidates (what ``targets.random_rollouts`` rolls out), random choices between
the two extreme forces, and "nothing, with probability 0.5 a random candidate". Each row's draws
from one seeded stream; the discounted return at gamma = 0.99 beside it.

    python docs/results/continuous/random_reach.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import data  # noqa: E402
from qmax.envs import GRIDDED  # noqa: E402

STEPS, GAMMA = 999, 0.99


def main() -> None:
    env = GRIDDED["mountaincar_continuous"]
    d = data.load_or_collect(env, tempfile.mkdtemp(), 20000, 0)
    g = torch.Generator().manual_seed(0)
    n = d.s_t.shape[0]
    policies = {
        "uniformly random candidates": lambda: torch.randint(0, 21, (n,), generator=g),
        "nothing, with probability 0.5 a random candidate": lambda: torch.where(
            torch.rand(n, generator=g) < 0.5,
            torch.randint(0, 21, (n,), generator=g),
            torch.full((n,), 10),
        ),
        "random choices between the two extreme forces": lambda: (
            torch.randint(0, 2, (n,), generator=g) * 20
        ),
    }
    for label, pick in policies.items():
        s, alive = d.s_t.clone(), torch.ones(n, dtype=torch.bool)
        ret = torch.zeros(n, dtype=torch.float64)
        for t in range(STEPS):
            a = pick()
            s_next = env.step(s, a)
            ret += torch.where(alive, env.reward(s, a, s_next) * GAMMA**t, 0.0)
            alive &= ~env.terminal(s_next)
            s = s_next
        reached = float((~alive).double().mean())
        print(f"{label:50s} reach the goal: {reached:.4f}  mean return {float(ret.mean()):7.3f}")


if __name__ == "__main__":
    main()
