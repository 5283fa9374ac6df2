"""Run an exported qmax controller (TorchScript, from src/export.py) in a Gymnasium environment.

Needs only torch and gymnasium: the controller maps observations (B, obs_dim) float32 to actions
(B,) int64, or for a continuous action's environment (Pendulum-v1, MountainCarContinuous-v0) to
box actions (B, 1) float32. Prints each episode's length, the mean return and whether the episodes
ended by termination or the time limit.

    python examples/run_controller.py controller.pt --env CartPole-v1 --episodes 20 --max-steps 5000
"""

from __future__ import annotations

import argparse
import json

import gymnasium
import numpy as np
import torch


def run_episodes(
    path: str, env_id: str, episodes: int, max_steps: int, seed: int
) -> tuple[list[int], list[float]]:
    extra = {"qmax.json": ""}
    controller = torch.jit.load(path, _extra_files=extra)
    meta = json.loads(extra["qmax.json"] or "{}")
    env = gymnasium.make(env_id, max_episode_steps=max_steps)
    lengths, returns = [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        steps, total, done = 0, 0.0, False
        while not done:
            with torch.no_grad():
                out = controller(torch.as_tensor(np.asarray(obs, np.float32)[None]))[0]
            a = out.numpy() if out.is_floating_point() else int(out)  # a box action, or an index
            obs, reward, terminated, truncated, _ = env.step(a)
            steps, total = steps + 1, total + float(reward)
            done = terminated or truncated
        lengths.append(steps)
        returns.append(total)
    env.close()
    print(f"controller: {meta.get('run_id', '?')} iteration {meta.get('iteration', '?')}")
    return lengths, returns


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controller")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=500, help="the episodes' time limit")
    p.add_argument("--seed", type=int, default=0, help="reset seeds seed, seed + 1, ...")
    args = p.parse_args()
    lengths, returns = run_episodes(
        args.controller, args.env, args.episodes, args.max_steps, args.seed
    )
    full = sum(n == args.max_steps for n in lengths)
    print(f"episode lengths: {lengths}")
    print(f"mean return: {np.mean(returns):.2f}")
    print(f"{full}/{len(lengths)} episodes reached the time limit of {args.max_steps} steps")


if __name__ == "__main__":
    main()
