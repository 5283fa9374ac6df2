"""The offline dataset: random-policy transitions of an environment's Gymnasium twin, cached.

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

from qmax.data import cache
from qmax.envs import Env

log = logging.getLogger(__name__)

CACHE_FORMAT = 1


@dataclass(frozen=True)
class Transitions:
    """A batch of transitions ``(s_t, a_t, r_t, s_tp1, terminal_t)``."""

    s_t: torch.Tensor  # (N, d) float64
    a_t: torch.Tensor  # (N,) int64 in [0, A)
    r_t: torch.Tensor  # (N,) float64, the environment's reward R(s_t, a_t, s_tp1)
    s_tp1: torch.Tensor  # (N, d) float64
    terminal_t: torch.Tensor  # (N,) bool: s_tp1 is terminal (not set on time-limit truncation)
    episode_start: torch.Tensor | None = None  # (N,) bool where the data says (a user's file)

    def __len__(self) -> int:
        return self.s_t.shape[0]

    def subset(self, idx: torch.Tensor) -> Transitions:
        """The rows ``idx`` (``episode_start`` is dropped: a subset's episodes are not the data's)."""
        return Transitions(*(getattr(self, f)[idx] for f in _FIELDS))


_FIELDS = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")


def episode_starts(tr: Transitions) -> torch.Tensor:
    """Which transitions start a logged episode: ``tr.episode_start`` where the data gives it;
    else the first one, and every one whose ``s_t`` is not the previous transition's ``s_tp1`` or
    that follows a terminal transition (a reset). (N,) bool.

    In data collected by :func:`collect` (episodes back to back) these are exactly the resets,
    so their states are draws from the environment's reset distribution.
    """
    if tr.episode_start is not None:
        return tr.episode_start.clone()
    start = torch.ones(len(tr), dtype=torch.bool)
    if len(tr) > 1:
        continued = (tr.s_t[1:] == tr.s_tp1[:-1]).all(dim=1) & ~tr.terminal_t[:-1]
        start[1:] = ~continued
    return start


def collect(env: Env, size: int, seed: int) -> Transitions:
    """``size`` transitions of a uniformly random policy on ``gymnasium.make(env.gym_id)``.

    The environment is reset (seeded once with ``seed``) on termination or truncation (its time
    limit); actions come from the action space seeded with ``seed``. States are the environment's
    float64 internal state (``env.get_state``; observations may be a float32 copy or another
    representation), so the dataset agrees with :mod:`qmax.envs` exactly; the reward is ours
    (``env.reward``: the paper's shaped reward for cart-pole), and ``terminal_t`` is Gymnasium's
    ``terminated`` (never set by truncation). A problem known only through Gymnasium
    (``env.observed``) gives its observations as the states and its own rewards.
    """
    gym_env = gymnasium.make(env.gym_id)
    gym_env.action_space.seed(seed)
    obs, _ = gym_env.reset(seed=seed)
    d = env.state_dim
    s_t = np.empty((size, d), dtype=np.float64)
    s_tp1 = np.empty((size, d), dtype=np.float64)
    a_t = np.empty(size, dtype=np.int64)
    r_t = np.empty(size, dtype=np.float64)
    terminal_t = np.empty(size, dtype=bool)
    draw = random_actions(env, gym_env, seed)
    for t in range(size):
        s_t[t] = state_now(env, gym_env, obs)
        a = draw()
        obs, r_t[t], terminated, truncated, _ = gym_env.step(env.gym_action(a))
        a_t[t] = a
        s_tp1[t] = state_now(env, gym_env, obs)
        terminal_t[t] = terminated
        if terminated or truncated:
            obs, _ = gym_env.reset()
    gym_env.close()
    return collected(env, s_t, a_t, s_tp1, terminal_t, gym_rewards=r_t)


def random_actions(env: Env, gym_env, seed: int):
    """The uniformly random policy's next action, ``draw() -> int``: Gymnasium's action space's
    own ``sample()`` (seeded by the caller), or for the grid view of a continuous action
    (``env.action_values``) a uniform grid index from a generator seeded by ``seed``."""
    if env.action_values is None:
        return lambda: int(gym_env.action_space.sample())
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(2,)))
    g = len(env.action_values)
    return lambda: int(rng.integers(g))


def state_now(env: Env, gym_env, obs) -> np.ndarray:
    """The state a collection logs after a reset or step: the internal state
    (``env.get_state``), or, for a problem known only through Gymnasium, the observation
    ``obs``. (d,) float64."""
    return np.asarray(obs, dtype=np.float64) if env.observed else env.get_state(gym_env.unwrapped)


def collected(
    env: Env,
    s_t: np.ndarray,
    a_t: np.ndarray,
    s_tp1: np.ndarray,
    terminal_t: np.ndarray,
    episode_start: np.ndarray | None = None,
    *,
    gym_rewards: np.ndarray,
) -> Transitions:
    """Transitions from the arrays a collection filled, with our reward ``env.reward(s_t, a_t,
    s_tp1)`` (not Gymnasium's), or Gymnasium's ``gym_rewards`` for a problem known only through
    Gymnasium (``env.observed``)."""
    s_t_t, a_t_t, s_tp1_t = torch.from_numpy(s_t), torch.from_numpy(a_t), torch.from_numpy(s_tp1)
    r_t = (
        torch.from_numpy(gym_rewards.astype(np.float64))
        if env.observed
        else env.reward(s_t_t, a_t_t, s_tp1_t)
    )
    return Transitions(
        s_t=s_t_t,
        a_t=a_t_t,
        r_t=r_t,
        s_tp1=s_tp1_t,
        terminal_t=torch.from_numpy(terminal_t),
        episode_start=None if episode_start is None else torch.from_numpy(episode_start),
    )


def cache_metadata(env: Env, size: int, seed: int) -> dict:
    """What a cache must have been built with to be used for this request."""
    return {
        "format": CACHE_FORMAT,
        "env": env.gym_id,
        "policy": "uniform random",
        "size": size,
        "seed": seed,
        "gymnasium_version": gymnasium.__version__,
        "reward": env.reward_definition,
    }


def cache_paths(cache_dir: str | Path, env: Env, size: int, seed: int) -> tuple[Path, Path]:
    stem = Path(cache_dir) / f"{env.name}_random_n{size}_seed{seed}"
    return stem.with_suffix(".npz"), stem.with_suffix(".json")


def load_or_collect(env: Env, cache_dir: str | Path, size: int, seed: int) -> Transitions:
    """``env``'s dataset for ``(size, seed)``: from the cache when valid, else collected anew."""
    npz, meta_path = cache_paths(cache_dir, env, size, seed)
    data, _ = cache.load_or_build(
        npz, meta_path, cache_metadata(env, size, seed),
        read=lambda path: read_cached(path, size),
        build=lambda: collect(env, size, seed),
        save=save_arrays, what="dataset", logger=log,
        building=f"collecting {size} random-policy transitions of {env.gym_id} (seed {seed})",
    )  # fmt: skip
    return data


def read_cached(
    npz: Path, size: int, fields: tuple[str, ...] = _FIELDS
) -> tuple[Transitions | None, str | None]:
    """A cached dataset's arrays ``fields`` (a controller's data add ``episode_start``), refused
    when it does not hold ``size`` transitions (:func:`qmax.data.cache.load_or_build`'s read)."""
    with np.load(npz, allow_pickle=False) as f:
        data = Transitions(*(torch.from_numpy(np.array(f[k])) for k in fields))
    if len(data) != size:
        return None, f"cache holds {len(data)} transitions, not {size}"
    return data, None


def save_arrays(data: Transitions, path: Path, fields: tuple[str, ...] = _FIELDS) -> None:
    """The arrays ``fields`` of ``data`` as an ``.npz`` (:func:`read_cached` reads them back)."""
    np.savez(path, **{k: getattr(data, k).numpy() for k in fields})
