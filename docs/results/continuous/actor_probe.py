"""A probe of the next step, an actor: a deterministic policy regressed onto a finished run's grid
policy, played in Gymnasium with continuous torques. Not the method (its policy stays the
grid's); a question for it: does a regression onto the best candidate keep what the grid policy
does, and what does it change?

The run's selected controller (``qmax.interop.export``) labels 40,000 states, the dataset's
20,000 ``s_t`` and 20,000 uniform over angle in [-pi, pi) and velocity in [-8, 8], with its
torque ``a*(s)``. The actor ``u(s) = 2 tanh(f(cos th, sin th, thdot / 8))``, ``f`` a 64 x 64 ReLU
MLP (seed 0), is fitted by the mean squared error to ``a*`` (Adam, learning rate 1e-3, batch
256, 300 epochs). The grid policy, the actor, and the actor rounded to the nearest candidate each
play 100 episodes of ``Pendulum-v1`` (reset seeds 0-99); printed: mean return and success (upright
and still in each of the last 50 states).

    python docs/results/continuous/actor_probe.py --tracking-uri sqlite:///STORE/mlflow.db \\
        --run RUN_ID --data STORE/cache/pendulum_random_n20000_seed0.npz
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import gymnasium
import numpy as np
import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import analysis  # noqa: E402
from qmax.envs import GRIDDED  # noqa: E402
from qmax.interop import export  # noqa: E402

VIEW = GRIDDED["pendulum"]


def features(th: torch.Tensor, thdot: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(th), torch.sin(th), thdot / 8], 1)


def fit_actor(x: torch.Tensor, labels: torch.Tensor) -> torch.nn.Module:
    torch.manual_seed(0)
    f = torch.nn.Sequential(
        torch.nn.Linear(3, 64), torch.nn.ReLU(), torch.nn.Linear(64, 64), torch.nn.ReLU(),
        torch.nn.Linear(64, 1),
    )  # fmt: skip
    opt = torch.optim.Adam(f.parameters(), 1e-3)
    for _ in range(300):
        perm = torch.randperm(len(x))
        for i in range(0, len(x), 256):
            b = perm[i : i + 256]
            loss = ((2 * torch.tanh(f(x[b]))[:, 0] - labels[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return f


def play(policy, episodes: int = 100) -> tuple[float, float]:
    """(mean return, success) of ``policy(obs (1, 3) float32) -> torque`` in Pendulum-v1."""
    g = gymnasium.make(VIEW.gym_id)
    returns, successes = [], []
    for seed in range(episodes):
        obs, _ = g.reset(seed=seed)
        total, states, done = 0.0, [], False
        while not done:
            with torch.no_grad():
                u = float(policy(torch.from_numpy(np.asarray(obs, np.float32)[None])))
            obs, r, terminated, truncated, _ = g.step(np.array([u], np.float32))
            total += float(r)
            states.append(VIEW.get_state(g.unwrapped))
            done = terminated or truncated
        returns.append(total)
        successes.append(bool(VIEW.settled(torch.from_numpy(np.stack(states[-50:]))).all()))
    g.close()
    return float(np.mean(returns)), float(np.mean(successes))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tracking-uri", required=True)
    p.add_argument("--run", required=True, help="a finished pendulum run's id")
    p.add_argument("--data", required=True, help="its dataset's cached .npz (s_t)")
    args = p.parse_args(argv)
    ctrl = export.script(export.from_run(analysis.open_store(args.tracking_uri), args.run))
    values = torch.tensor(VIEW.action_values, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    s = torch.from_numpy(np.load(args.data)["s_t"]).float()
    uniform = torch.stack(
        [torch.rand(20_000, generator=g) * 2 * math.pi - math.pi,
         torch.rand(20_000, generator=g) * 16 - 8], 1,
    )  # fmt: skip
    s = torch.cat([s, uniform])
    labels = values[
        ctrl.action_index(torch.stack([torch.cos(s[:, 0]), torch.sin(s[:, 0]), s[:, 1]], 1))
    ]
    x = features(s[:, 0], s[:, 1])
    f = fit_actor(x, labels)
    with torch.no_grad():
        mse = float(((2 * torch.tanh(f(x))[:, 0] - labels) ** 2).mean())

    def actor(o: torch.Tensor) -> torch.Tensor:
        return 2 * torch.tanh(f(torch.stack([o[:, 0], o[:, 1], o[:, 2] / 8], 1)))[0, 0]

    print(f"run {args.run}, selected iteration {ctrl.iteration}; the actor's MSE {mse:.4f}")
    for name, policy in (
        ("the grid policy", lambda o: ctrl(o)[0, 0]),
        ("the actor", actor),
        (
            "the actor rounded to the grid",
            lambda o: values[torch.argmin((values - actor(o)).abs())],
        ),
    ):
        mean_return, success = play(policy)
        print(f"  {name}: mean return {mean_return:.1f}, success {success:.2f}")


if __name__ == "__main__":
    main()
