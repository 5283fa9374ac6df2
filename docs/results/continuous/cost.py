"""Compiled cost per state-step of a rollout (a random 64-unit network, 2,000 rows x 200 steps,
no termination): the grid views (21 candidates) against mountain car (3 actions), and an actor's
rollouts on the grid views (``policy.actor``: one actor pass per step), compiled and on torch,
interleaved in one process, the minimum of 3 repeats (this machine is shared); the ratios are
against the grid policy's compiled rollouts of the same env in the same run.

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
from qmax.method import backends  # noqa: E402
from qmax.method.actor import Actor  # noqa: E402
from qmax.method.networks import QNetwork  # noqa: E402
from qmax.models.equations import EquationsModel  # noqa: E402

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
            if env.action_values is None:
                continue
            actor = Actor((64,), "relu", torch.Generator().manual_seed(0), state_dim=2,
                          n_actions=env.n_actions)  # fmt: skip
            model = EquationsModel(env)
            for backend in ("numba", "torch"):
                backends.rollout_values(model, actor, s0[:10], 5, 0.99, backend)  # compile
                t = time.perf_counter()
                backends.rollout_values(model, actor, s0, STEPS, 0.99, backend)
                per = (time.perf_counter() - t) / (ROWS * STEPS) * 1e9
                ns.setdefault(f"{name} actor {backend}", []).append(per)
    for name, v in ns.items():
        base = name.split()[0]
        a = envs.get(base).n_actions
        ratio = "" if name == base else f"  {min(v) / min(ns[base]):5.2f}x the grid policy's"
        print(f"{name:37s} A={a:2d}  {min(v):7.1f} ns per state-step (min of 3){ratio}")


if __name__ == "__main__":
    main()
