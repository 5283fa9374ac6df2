"""Compiled cost per state-step of a rollout (a random 64-unit network, 2,000 rows x 200 steps,
no termination): the grid views (21 candidates) against mountain car (3 actions), interleaved
in one process, the minimum of 3 repeats (this machine is shared).

    python docs/results/continuous/cost.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import envs  # noqa: E402
from qmax.compiled import kernels  # noqa: E402
from qmax.method.networks import QNetwork  # noqa: E402

ROWS, STEPS = 2000, 200
NAMES = ("pendulum", "mountaincar_continuous", "mountaincar")


def main() -> None:
    ns: dict[str, list[float]] = {}
    for _ in range(3):
        for name in NAMES:
            env = envs.get(name)
            net = QNetwork((64,), "relu", torch.Generator().manual_seed(0),
                           state_dim=env.state_dim, n_actions=env.n_actions)  # fmt: skip
            s0 = env.reset_states(ROWS, torch.Generator().manual_seed(1))
            kernels.rollout_values(env, net, s0[:10], 5, 0.99)  # compile or load the kernel
            t = time.perf_counter()
            kernels.rollout_values(env, net, s0, STEPS, 0.99)
            ns.setdefault(name, []).append((time.perf_counter() - t) / (ROWS * STEPS) * 1e9)
    for name, v in ns.items():
        a = envs.get(name).n_actions
        print(f"{name:24s} A={a:2d}  {min(v):7.1f} ns per state-step (min of 3)")


if __name__ == "__main__":
    main()
