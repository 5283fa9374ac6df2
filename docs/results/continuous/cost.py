"""Compiled cost per state-step of a rollout (a random 64-unit network, 2,000 rows x 200 steps,
no termination): the grid views (21 candidates) against mountain car (3 actions), and an actor's
rollouts on the grid views (``policy.actor``: one actor pass per step, on the state's features),
compiled and on torch; then the same on a learned model of ``experiment=offline``'s shape (5
members of 64 x 64, fitted for 2 epochs on 2,000 random transitions: the cost does not depend on
the fit). Interleaved in one process, the minimum of 3 repeats (this machine is shared); the
ratios are against the grid policy's compiled rollouts of the same env and model in the same run.

    python docs/results/continuous/cost.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import data, envs  # noqa: E402
from qmax.method import backends  # noqa: E402
from qmax.method.actor import Actor  # noqa: E402
from qmax.method.networks import QNetwork  # noqa: E402
from qmax.models import learned  # noqa: E402
from qmax.models.equations import EquationsModel  # noqa: E402

ROWS, STEPS = 2000, 200
NAMES = ("pendulum", "mountaincar_continuous", "mountaincar")


def learned_model(env) -> learned.LearnedModel:
    d = data.load_or_collect(env, tempfile.mkdtemp(), 2000, 0)
    fit = learned.EnsembleSettings(
        members=5, hidden=(64, 64), activation="silu", lr=1e-3, batch_size=256, max_epochs=2,
        patience=20, val_fraction=0.2, reward="known", termination="known", seed=0,
        periodic=env.periodic,
    )  # fmt: skip
    use = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=20)
    ens = learned.fit_ensemble(d, fit)[0]
    return learned.LearnedModel(ens, use, env, reward="known", generator=torch.Generator())


def timed(model, policy, s0, backend: str) -> float:
    backends.rollout_values(model, policy, s0[:10], 5, 0.99, backend)  # compile or load
    t = time.perf_counter()
    backends.rollout_values(model, policy, s0, STEPS, 0.99, backend)
    return (time.perf_counter() - t) / (ROWS * STEPS) * 1e9


def main() -> None:
    torch.set_num_threads(1)
    ns: dict[str, list[float]] = {}
    models = {name: {"": EquationsModel(envs.get(name))} for name in NAMES}
    for name in NAMES[:2]:
        models[name][" learned"] = learned_model(envs.get(name))
    for _ in range(3):
        for name in NAMES:
            env = envs.get(name)
            net = QNetwork((64,), "relu", torch.Generator().manual_seed(0),
                           state_dim=env.state_dim, n_actions=env.n_actions)  # fmt: skip
            s0 = env.reset_states(ROWS, torch.Generator().manual_seed(1))
            for where, model in models[name].items():
                ns.setdefault(name + where, []).append(timed(model, net, s0, "numba"))
                if env.action_values is None:
                    continue
                actor = Actor((64,), "relu", torch.Generator().manual_seed(0), state_dim=2,
                              n_actions=env.n_actions, periodic=env.periodic, states=s0)  # fmt: skip
                for backend in ("numba", "torch"):
                    per = timed(model, actor, s0, backend)
                    ns.setdefault(f"{name}{where} actor {backend}", []).append(per)
    for name, v in ns.items():
        base = name.removesuffix(" actor numba").removesuffix(" actor torch")
        a = envs.get(name.split()[0]).n_actions
        ratio = "" if name == base else f"  {min(v) / min(ns[base]):5.2f}x the grid policy's"
        print(f"{name:45s} A={a:2d}  {min(v):7.1f} ns per state-step (min of 3){ratio}")


if __name__ == "__main__":
    main()
