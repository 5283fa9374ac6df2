"""Store a schema .npz (e.g. from examples/gymnasium_to_npz.py) as a dataset in the local Minari
store, episode by episode (split at ``episode_start``; a last episode cut by the file's end is
marked truncated). Imports only gymnasium, numpy and minari (``pip install 'qmax[minari]'``).

    python examples/npz_to_minari.py cartpole.npz --id cartpole/random-v0 --env CartPole-v1
    python src/main.py dataset=minari dataset.id=cartpole/random-v0 env=none dynamics=learned
"""

from __future__ import annotations

import argparse

import gymnasium
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer


def episodes(arrays: dict[str, np.ndarray]) -> list[EpisodeBuffer]:
    """One buffer per logged episode: observations ``[s_t of its steps..., last s_tp1]``."""
    starts = np.flatnonzero(arrays["episode_start"])
    ends = [*starts[1:], len(arrays["a_t"])]
    out = []
    for b, e in zip(starts, ends, strict=True):
        term = arrays["terminal_t"][b:e]
        trunc = np.zeros(e - b, dtype=bool)
        trunc[-1] = not term[-1]  # cut by a time limit, or by the end of the file
        out.append(
            EpisodeBuffer(
                observations=np.concatenate([arrays["s_t"][b:e], arrays["s_tp1"][e - 1 : e]]),
                actions=arrays["a_t"][b:e],
                rewards=arrays["r_t"][b:e],
                terminations=term,
                truncations=trunc,
            )
        )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("npz")
    p.add_argument("--id", required=True, help="NAMESPACE/NAME-vN in the local Minari store")
    p.add_argument("--env", default="CartPole-v1", help="the Gymnasium id the data came from")
    args = p.parse_args()
    with np.load(args.npz) as f:
        arrays = {k: f[k] for k in f.files}
    buffers = episodes(arrays)
    ds = minari.create_dataset_from_buffers(
        args.id, buffers, env=gymnasium.make(args.env), algorithm_name="uniform random policy"
    )
    print(f"{args.id}: {ds.total_episodes} episodes, {ds.total_steps} steps")


if __name__ == "__main__":
    main()
