"""The offline dataset: random-policy transitions of Gymnasium ``CartPole-v1``, cached on disk.

The cache is one ``.npz`` (the arrays) and one ``.json`` beside it (metadata and the SHA-256 of
the ``.npz``). A cache whose metadata does not match the request, that cannot be read, or whose
checksum fails is never used: it is rebuilt, and the log says why.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch

from qmax import cache, cartpole

log = logging.getLogger(__name__)

CACHE_FORMAT = 1


@dataclass(frozen=True)
class Transitions:
    """A batch of transitions ``(s_t, a_t, r_t, s_tp1, terminal_t)``."""

    s_t: torch.Tensor  # (N, 4) float64
    a_t: torch.Tensor  # (N,) int64 in {0, 1}
    r_t: torch.Tensor  # (N,) float64, the paper's reward on s_tp1
    s_tp1: torch.Tensor  # (N, 4) float64
    terminal_t: torch.Tensor  # (N,) bool: s_tp1 is terminal (not set on time-limit truncation)

    def __len__(self) -> int:
        return self.s_t.shape[0]

    def subset(self, idx: torch.Tensor) -> Transitions:
        return Transitions(*(getattr(self, f)[idx] for f in _FIELDS))


_FIELDS = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")


def collect(size: int, seed: int) -> Transitions:
    """``size`` transitions of a uniformly random policy on ``gymnasium.make("CartPole-v1")``.

    The environment is reset (seeded once with ``seed``) on termination or truncation; actions
    come from the action space seeded with ``seed``. States are the environment's float64 internal
    state (its observations are a float32 copy), so the dataset agrees with :mod:`qmax.cartpole`
    exactly; the reward is the paper's, computed on ``s_tp1``.
    """
    env = gymnasium.make("CartPole-v1")
    env.action_space.seed(seed)
    env.reset(seed=seed)
    s_t = np.empty((size, 4), dtype=np.float64)
    s_tp1 = np.empty((size, 4), dtype=np.float64)
    a_t = np.empty(size, dtype=np.int64)
    terminal_t = np.empty(size, dtype=bool)
    for t in range(size):
        s_t[t] = env.unwrapped.state
        a = int(env.action_space.sample())
        _, _, terminated, truncated, _ = env.step(a)
        a_t[t] = a
        s_tp1[t] = env.unwrapped.state
        terminal_t[t] = terminated
        if terminated or truncated:
            env.reset()
    env.close()
    s_tp1_t = torch.from_numpy(s_tp1)
    return Transitions(
        s_t=torch.from_numpy(s_t),
        a_t=torch.from_numpy(a_t),
        r_t=cartpole.reward(s_tp1_t),
        s_tp1=s_tp1_t,
        terminal_t=torch.from_numpy(terminal_t),
    )


def cache_metadata(size: int, seed: int) -> dict:
    """What a cache must have been built with to be used for this request."""
    return {
        "format": CACHE_FORMAT,
        "env": "CartPole-v1",
        "policy": "uniform random",
        "size": size,
        "seed": seed,
        "gymnasium_version": gymnasium.__version__,
        "reward": cartpole.REWARD_DEFINITION,
    }


def cache_paths(cache_dir: str | Path, size: int, seed: int) -> tuple[Path, Path]:
    stem = Path(cache_dir) / f"cartpole_random_n{size}_seed{seed}"
    return stem.with_suffix(".npz"), stem.with_suffix(".json")


def _read(npz: Path) -> Transitions:
    with np.load(npz, allow_pickle=False) as f:
        return Transitions(*(torch.from_numpy(np.array(f[k])) for k in _FIELDS))


def load_or_collect(cache_dir: str | Path, size: int, seed: int) -> Transitions:
    """The dataset for ``(size, seed)``: from the cache when it is valid, else collected anew."""
    npz, meta_path = cache_paths(cache_dir, size, seed)
    expected = cache_metadata(size, seed)
    problem = cache.problem(npz, meta_path, expected)
    if problem is None:
        try:
            data = _read(npz)
            if len(data) == size:
                log.info("dataset: using cache %s", npz)
                return data
            problem = f"cache holds {len(data)} transitions, not {size}"
        except (OSError, ValueError, KeyError) as err:
            problem = f"cache {npz} is unreadable ({err})"
    if problem != cache.NO_CACHE:
        log.warning("dataset: rebuilding %s because %s", npz, problem)
    else:
        log.info("dataset: collecting %d random-policy transitions (seed %d)", size, seed)
    data = collect(size, seed)
    arrays = {k: getattr(data, k).numpy() for k in _FIELDS}
    cache.write(npz, meta_path, expected, lambda tmp: np.savez(tmp, **arrays))
    return data
