"""Log random-policy episodes of a Gymnasium environment into qmax's dataset schema (an .npz).

This stands for "the user's own script": it imports only gymnasium and numpy. The saved states
are the environment's observations, the rewards Gymnasium's own (CartPole-v1: 1 per step).

    python examples/gymnasium_to_npz.py --env CartPole-v1 --transitions 20000 --out cartpole.npz
    python src/main.py dataset=file dataset.path=$PWD/cartpole.npz env=none dynamics=learned
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np


def log_episodes(env_id: str, transitions: int, seed: int) -> dict[str, np.ndarray]:
    """``transitions`` steps of a uniformly random policy, episodes back to back."""
    env = gymnasium.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list] = {k: [] for k in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")}
    start = []
    new_episode = True
    for _ in range(transitions):
        a = int(env.action_space.sample())
        nxt, r, terminated, truncated, _ = env.step(a)
        for k, v in zip(rows, (obs, a, r, nxt, terminated), strict=True):
            rows[k].append(v)
        start.append(new_episode)
        new_episode = terminated or truncated
        obs = env.reset()[0] if new_episode else nxt
    env.close()
    return {
        "s_t": np.asarray(rows["s_t"], dtype=np.float32),
        "a_t": np.asarray(rows["a_t"], dtype=np.int64),
        "r_t": np.asarray(rows["r_t"], dtype=np.float64),
        "s_tp1": np.asarray(rows["s_tp1"], dtype=np.float32),
        "terminal_t": np.asarray(rows["terminal_t"], dtype=bool),
        "episode_start": np.asarray(start, dtype=bool),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--transitions", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    arrays = log_episodes(args.env, args.transitions, args.seed)
    np.savez(args.out, **arrays)
    print(
        f"{args.out}: {len(arrays['a_t'])} transitions, {int(arrays['episode_start'].sum())} "
        f"episodes, {int(arrays['terminal_t'].sum())} terminal"
    )


if __name__ == "__main__":
    main()
