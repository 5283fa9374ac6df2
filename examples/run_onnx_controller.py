"""Run an exported qmax controller (ONNX, from src/export.py --format onnx) in a Gymnasium
environment with ONNX Runtime.

Needs only onnxruntime, numpy and gymnasium (neither torch nor qmax): the model maps observations
"observation" (B, obs_dim) float32 to the greedy actions "action" (B,) int64, or for a continuous
action's environment (Pendulum-v1, MountainCarContinuous-v0) the box actions (B, 1) float32 (and
their "q_values" (B, A)). Prints each episode's length and return, how many ended by termination (a
goal reached, or a fall) and how many reached the time limit.

    python examples/run_onnx_controller.py controller.onnx --env CartPole-v1 --episodes 20 --max-steps 5000
    python examples/run_onnx_controller.py pendulum.onnx --env Pendulum-v1 --max-steps 200
"""

from __future__ import annotations

import argparse
import json

import gymnasium
import numpy as np
import onnxruntime


def run_episodes(
    path: str, env_id: str, episodes: int, max_steps: int, seed: int
) -> tuple[list[int], list[float], int]:
    session = onnxruntime.InferenceSession(path, providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map.get("qmax.json", "{}"))
    env = gymnasium.make(env_id, max_episode_steps=max_steps)
    lengths, returns, ended = [], [], 0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        steps, total, done = 0, 0.0, False
        while not done:
            (action,) = session.run(["action"], {"observation": np.asarray(obs, np.float32)[None]})
            a = action[0] if action.dtype == np.float32 else int(action[0])  # a box, or an index
            obs, reward, terminated, truncated, _ = env.step(a)
            steps, total = steps + 1, total + float(reward)
            done = terminated or truncated
        lengths.append(steps)
        returns.append(total)
        ended += bool(terminated)
    env.close()
    print(f"controller: {meta.get('run_id', '?')} iteration {meta.get('iteration', '?')}")
    return lengths, returns, ended


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("controller")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=500, help="the episodes' time limit")
    p.add_argument("--seed", type=int, default=0, help="reset seeds seed, seed + 1, ...")
    args = p.parse_args()
    lengths, returns, ended = run_episodes(
        args.controller, args.env, args.episodes, args.max_steps, args.seed
    )
    full = sum(n == args.max_steps for n in lengths)
    print(f"episode lengths: {lengths}")
    print(f"mean return: {np.mean(returns):.2f}")
    print(f"{ended}/{len(lengths)} episodes ended by termination")
    print(f"{full}/{len(lengths)} episodes reached the time limit of {args.max_steps} steps")


if __name__ == "__main__":
    main()
