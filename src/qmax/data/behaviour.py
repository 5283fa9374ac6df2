"""Data from a controller (``dataset=controller`` and the data regimes): transitions of a
behaviour policy on an environment's Gymnasium twin, checked before any run, cached, and
described by the statistics a run logs.

The behaviour policy at step ``t``, on Gymnasium's observation ``o_t``::

    a_t = uniform random action   with probability epsilon (the action space's own sample)
    a_t = controller(o_t)         otherwise

The controller is a TorchScript file as ``src/export.py`` writes it (``(B, obs_dim)`` float32
observations -> ``(B,)`` integer actions; on a continuous action, ``(B, 1)`` box actions, logged
as the nearest candidates), or one of the environment's built-in controllers
(:data:`BUILTIN`, named ``builtin:NAME``). ``random_part`` of the transitions come first from the
uniformly random policy (epsilon 1), then the environment is reset and the controller takes
over: the mixed regime.

The collection is :func:`qmax.data.collect`'s, step for step: one ``gymnasium.make(id)``, reset
seeded once with ``seed`` and again (unseeded) on termination or truncation (its time limit),
the random actions drawn by its action space seeded with ``seed``; the coin that decides a
random action is a child stream of the seed (``SeedSequence(seed, spawn_key=(1,))``), so
epsilon = 1 (or ``random_part`` = 1) gives exactly ``data.collect``'s transitions. States are the
environment's float64 internal state, the reward is :attr:`qmax.envs.Env.reward`, ``terminal_t``
is Gymnasium's ``terminated``; ``episode_start`` marks every reset (time limits and the switch
of the mixed regime included), so episodes and terminals are explicit in the data.

Every problem with the controller raises :class:`ControllerDataError` (a
:class:`qmax.data.user_data.DatasetError`) naming the controller and what is wrong; :func:`load`
makes one call on a reset observation, so that a bad file is refused before any run or cache
exists.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np
import torch

from qmax.data import Transitions, cache, episode_starts
from qmax.data.transitions import collected, random_actions, read_cached, save_arrays, state_now
from qmax.data.user_data import DatasetError
from qmax.envs import Env, grid, mountaincar_continuous, pendulum  # the continuous controllers

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
BUILTIN_PREFIX = "builtin:"
_FIELDS = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t", "episode_start")

# Cart-pole's balancing rule: push right when k . (x, x_dot, theta, theta_dot) > 0. The gains
# are the discrete LQR gain of Gymnasium's equations linearised at the upright state (tau 0.02,
# Q = diag(10, 1, 100, 1), R = 1), scaled so that theta's is 1 and rounded; as a bang-bang rule
# on the +-10 N force it keeps every one of 1,000 reset states upright for 5,000 steps.
BALANCE_GAINS = np.array([0.07, 0.1, 1.0, 0.25])


def _balance(obs: np.ndarray) -> np.ndarray:
    """Cart-pole: (B, 4) observations -> 1 (push right) where ``BALANCE_GAINS . o > 0``."""
    return (obs.astype(np.float64) @ BALANCE_GAINS > 0).astype(np.int64)


def _swing_up(obs: np.ndarray) -> np.ndarray:
    """Acrobot, energy pumping: the torque +1 (action 2) when ``dtheta2 > 0``, else -1 (0). The
    actuator's power ``torque * dtheta2`` is then never negative, so the links gain energy
    every step until the tip swings above the bar (84 steps on average from a reset)."""
    return np.where(obs[:, 5] > 0, 2, 0).astype(np.int64)


def _push(obs: np.ndarray) -> np.ndarray:
    """Mountain car: push (2 right, 0 left) in the direction of the velocity, which pumps
    energy into the swing."""
    return np.where(obs[:, 1] > 0, 2, 0).astype(np.int64)


def _heuristic(obs: np.ndarray) -> np.ndarray:
    """Lunar lander: Gymnasium's own ``heuristic`` lander (``gymnasium.envs.box2d.
    lunar_lander.heuristic``, discrete branch), row by row of a batch. It steers the angle
    toward the pad, ``angle_todo = (clip(0.5 x + vx, +-0.4) - angle) / 2 - angular velocity``,
    and holds a height proportional to the offset, ``hover_todo = (0.55 |x| - y) / 2 - vy / 2``
    (after a leg's contact only ``-vy / 2``); then the main engine (2) where ``hover_todo >
    |angle_todo|`` and ``> 0.05``, else the right engine (3) below an ``angle_todo`` of -0.05,
    the left one (1) above 0.05, nothing (0) between."""
    o = obs.astype(np.float64)
    x, y, vx, vy, angle, omega, left, right = o.T
    angle_targ = np.clip(x * 0.5 + vx * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * np.abs(x)
    angle_todo = (angle_targ - angle) * 0.5 - omega * 1.0
    hover_todo = (hover_targ - y) * 0.5 - vy * 0.5
    contact = (left != 0) | (right != 0)
    angle_todo = np.where(contact, 0.0, angle_todo)
    hover_todo = np.where(contact, -vy * 0.5, hover_todo)
    main = (hover_todo > np.abs(angle_todo)) & (hover_todo > 0.05)
    return np.select([main, angle_todo < -0.05, angle_todo > 0.05], [2, 3, 1], default=0).astype(
        np.int64
    )


def _on_grid(module) -> Callable[[np.ndarray], np.ndarray]:
    """A continuous env module's ``controller`` as the grid index of the nearest grid action
    (:func:`qmax.envs.grid.nearest`: the action logged, and sent, is the grid's)."""
    return lambda obs: grid.nearest(module.GRID, module.controller(obs)[..., 0])


# env name -> built-in controller name -> (B, obs_dim) float32 observations -> (B,) int64
BUILTIN: dict[str, dict[str, Callable[[np.ndarray], np.ndarray]]] = {
    "cartpole": {"balance": _balance},
    "acrobot": {"swing_up": _swing_up},
    "mountaincar": {"push": _push},
    "lunarlander": {"heuristic": _heuristic},
    # the continuous envs' controllers (their modules: energy shaping then LQR; energy pumping)
    "pendulum": {"swing_up": _on_grid(pendulum)},
    "mountaincar_continuous": {"push": _on_grid(mountaincar_continuous)},
}


class ControllerDataError(DatasetError):
    """A controller that cannot make data; the message names it and the problem."""


@dataclass(frozen=True)
class BehaviourController:
    """A checked controller: ``act(obs (B, obs_dim) float32) -> (B,) int64`` (unchecked calls)."""

    spec: str  # dataset.controller as given: builtin:NAME or a file path
    ident: str  # builtin:NAME, or the file's SHA-256: what the data depend on
    act: Callable[[np.ndarray], np.ndarray]

    @property
    def builtin(self) -> bool:
        return self.spec.startswith(BUILTIN_PREFIX)


def builtin_names(env: Env) -> list[str]:
    return [BUILTIN_PREFIX + n for n in BUILTIN.get(env.name, {})]


def _torchscript_act(module, env: Env) -> Callable[[np.ndarray], np.ndarray]:
    """The module's actions on observations; on a continuous action's grid view, a box action
    per observation ((B, 1) floating, as an exported continuous controller emits) is logged as
    the nearest candidate (:func:`qmax.envs.grid.nearest`, as the built-in controllers' are)."""
    grid_values = None if env.action_values is None else np.asarray(env.action_values)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            out = module(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))
        if not isinstance(out, torch.Tensor):
            raise TypeError(f"it returned a {type(out).__name__}, not a tensor of actions")
        a = out.numpy()
        if grid_values is not None and a.ndim == 2 and a.shape[1] == 1 and a.dtype.kind == "f":
            return grid.nearest(grid_values, a[:, 0])
        return a

    return act


def checked_actions(ctrl: BehaviourController, obs: np.ndarray, env: Env, when: str) -> np.ndarray:
    """``ctrl``'s actions on ``obs`` (B, obs_dim), checked: shape (B,), integers in
    ``[0, A)``; :class:`ControllerDataError` naming the controller, ``when`` and the problem."""
    where = f"dataset.controller={ctrl.spec!r}"
    try:
        a = np.asarray(ctrl.act(obs))
    except Exception as err:  # a TorchScript shape check, a wrong dtype, ...
        lines = str(err).strip().splitlines()
        last = lines[-1].strip() if lines else ""  # TorchScript: the traceback, then the error
        why = (
            last if re.match(r"^\w+(Error|Exception): ", last) else f"{type(err).__name__}: {last}"
        )
        raise ControllerDataError(
            f"{where}: calling it on {when} (a batch of shape {tuple(obs.shape)} float32) "
            f"failed: {why}"
        ) from None
    b = obs.shape[0]
    if a.shape != (b,):
        raise ControllerDataError(
            f"{where}: on {when} (observations of shape {tuple(obs.shape)}) it returned shape "
            f"{a.shape}, expected ({b},): one action per observation"
        )
    if not np.issubdtype(a.dtype, np.integer):
        raise ControllerDataError(
            f"{where}: on {when} it returned dtype {a.dtype}, expected integer actions"
        )
    bad = (a < 0) | (a >= env.n_actions)
    if bad.any():
        raise ControllerDataError(
            f"{where}: on {when} it returned action {int(a[bad][0])}, outside [0, "
            f"{env.n_actions}) (env {env.name}'s actions: {', '.join(env.action_names)})"
        )
    return a.astype(np.int64)


def load(spec: str, env: Env) -> BehaviourController:
    """The controller ``spec`` (``builtin:NAME`` or a TorchScript file) for ``env``, checked by
    one call on a reset observation of ``gymnasium.make(env.gym_id)``: raises
    :class:`ControllerDataError` for an unknown built-in, a missing or unreadable file, a file
    exported for another environment, or a wrong output (shape, dtype, range)."""
    where = f"dataset.controller={spec!r}"
    if spec.startswith(BUILTIN_PREFIX):
        name = spec[len(BUILTIN_PREFIX) :]
        table = BUILTIN.get(env.name, {})
        if name not in table:
            raise ControllerDataError(
                f"{where}: env {env.name} has no built-in controller {name!r} (known: "
                f"{', '.join(builtin_names(env)) or 'none'}; or a TorchScript file)"
            )
        ctrl = BehaviourController(spec, spec, table[name])
    else:
        path = Path(spec).expanduser()
        if not path.is_file():
            raise ControllerDataError(
                f"{where}: no such file (a TorchScript controller as src/export.py writes it, "
                f"or one of {', '.join(builtin_names(env)) or 'no built-in controllers'})"
            )
        extra = {"qmax.json": ""}
        try:
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        except Exception as err:
            first = str(err).strip().splitlines()
            raise ControllerDataError(
                f"{where}: not a TorchScript file (torch.jit.load: {type(err).__name__}: "
                f"{first[0] if first else ''})"
            ) from None
        meta_env = _exported_env(extra["qmax.json"])
        if meta_env is not None and meta_env != env.name:
            raise ControllerDataError(
                f"{where}: it was exported from a run on env {meta_env}, this run's env is "
                f"{env.name}"
            )
        ctrl = BehaviourController(spec, cache.sha256(path), _torchscript_act(module, env))
    gym_env = gymnasium.make(env.gym_id)
    obs, _ = gym_env.reset(seed=0)
    gym_env.close()
    checked_actions(ctrl, np.asarray(obs, dtype=np.float32)[None], env, "a reset observation")
    return ctrl


def _exported_env(meta: str) -> str | None:
    try:
        env = json.loads(meta).get("env") if meta else None
    except (ValueError, AttributeError):
        return None
    return env if isinstance(env, str) else None


def collect(
    env: Env, ctrl: BehaviourController, size: int, seed: int, epsilon: float, random_part: float
) -> Transitions:
    """``size`` transitions of the behaviour policy (module docstring) on
    ``gymnasium.make(env.gym_id)``: the first ``round(size * random_part)`` of the uniformly
    random policy, then (after a reset) ``ctrl`` with a share ``epsilon`` of random actions."""
    gym_env = gymnasium.make(env.gym_id)
    gym_env.action_space.seed(seed)
    obs, _ = gym_env.reset(seed=seed)
    coin = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))
    n_random = round(size * random_part)
    d = env.state_dim
    s_t = np.empty((size, d), dtype=np.float64)
    s_tp1 = np.empty((size, d), dtype=np.float64)
    a_t = np.empty(size, dtype=np.int64)
    r_t = np.empty(size, dtype=np.float64)  # Gymnasium's (used for an observed problem)
    terminal_t = np.empty(size, dtype=bool)
    start = np.zeros(size, dtype=bool)
    start[0] = True
    draw = random_actions(env, gym_env, seed)
    for t in range(size):
        if t == n_random and t > 0 and not start[t]:  # the mixed regime: the controller's part
            obs, _ = gym_env.reset()
            start[t] = True
        s_t[t] = state_now(env, gym_env, obs)
        if t < n_random or coin.random() < epsilon:
            a = draw()
        else:
            o = np.asarray(obs, dtype=np.float32)[None]
            a = int(checked_actions(ctrl, o, env, f"the observation of step {t}")[0])
        obs, r_t[t], terminated, truncated, _ = gym_env.step(env.gym_action(a))
        a_t[t] = a
        s_tp1[t] = state_now(env, gym_env, obs)
        terminal_t[t] = terminated
        if terminated or truncated:
            obs, _ = gym_env.reset()
            if t + 1 < size:
                start[t + 1] = True
    gym_env.close()
    return collected(env, s_t, a_t, s_tp1, terminal_t, start, gym_rewards=r_t)


def cache_metadata(
    env: Env, ctrl: BehaviourController, size: int, seed: int, epsilon: float, random_part: float
) -> dict:
    """What a cache must have been built with to be used for this request."""
    return {
        "format": CACHE_FORMAT,
        "env": env.gym_id,
        "policy": "controller, epsilon uniformly random actions",
        "controller": ctrl.ident,  # builtin:NAME or the file's SHA-256
        "epsilon": float(epsilon),
        "random_part": float(random_part),
        "size": size,
        "seed": seed,
        "gymnasium_version": gymnasium.__version__,
        "reward": env.reward_definition,
    }


def cache_paths(cache_dir: str | Path, meta: dict, env: Env) -> tuple[Path, Path]:
    """``<env>_<controller>_eps<epsilon>[_random<part>]_n<size>_seed<seed>.npz`` (+ ``.json``);
    a file controller is named by the first 12 hex digits of its SHA-256."""
    who = meta["controller"].replace(BUILTIN_PREFIX, "builtin-")
    who = who if who.startswith("builtin-") else f"file-{who[:12]}"
    mix = f"_random{meta['random_part']:g}" if meta["random_part"] else ""
    stem = f"{env.name}_{who}_eps{meta['epsilon']:g}{mix}_n{meta['size']}_seed{meta['seed']}"
    path = Path(cache_dir) / stem
    return path.with_name(stem + ".npz"), path.with_name(stem + ".json")


def load_or_collect(
    env: Env,
    ctrl: BehaviourController,
    cache_dir: str | Path,
    size: int,
    seed: int,
    epsilon: float,
    random_part: float,
) -> Transitions:
    """The behaviour data of this request: from the cache when valid (metadata and checksum),
    else collected anew and cached (written only once complete)."""
    meta = cache_metadata(env, ctrl, size, seed, epsilon, random_part)
    npz, meta_path = cache_paths(cache_dir, meta, env)
    data, _ = cache.load_or_build(
        npz, meta_path, meta,
        read=lambda path: read_cached(path, size, _FIELDS),
        build=lambda: collect(env, ctrl, size, seed, epsilon, random_part),
        save=lambda data, path: save_arrays(data, path, _FIELDS), what="dataset", logger=log,
        building=f"collecting {size} transitions of {env.gym_id} with {ctrl.spec}, epsilon "
        f"{epsilon:g}, random part {random_part:g} (seed {seed})",
    )  # fmt: skip
    return data


def episodes(data: Transitions) -> list[tuple[int, int]]:
    """The logged episodes as ``(first row, end row)`` pairs (end exclusive), in order, from
    :func:`qmax.data.episode_starts`."""
    first = torch.nonzero(episode_starts(data)).flatten().tolist()
    return list(zip(first, [*first[1:], len(data)], strict=True))


def statistics(data: Transitions, env: Env) -> dict[str, float | int]:
    """The behaviour of collected data: over its complete episodes (those that end terminal or
    at the time limit of ``gymnasium.make(env.gym_id)``; an episode cut by the dataset's size
    or by the mixed regime's switch is left out) the number, mean return (the sum of the data's
    reward ``r_t``), and mean / min / max length; and the number of terminal transitions."""
    limit = gymnasium.spec(env.gym_id).max_episode_steps
    lengths, returns = [], []
    for i, j in episodes(data):
        if bool(data.terminal_t[j - 1]) or (limit is not None and j - i == limit):
            lengths.append(j - i)
            returns.append(float(data.r_t[i:j].sum()))
    nan = math.nan
    return {
        "episodes": len(lengths),
        "mean_return": float(np.mean(returns)) if returns else nan,
        "mean_episode_length": float(np.mean(lengths)) if lengths else nan,
        "min_episode_length": min(lengths) if lengths else 0,
        "max_episode_length": max(lengths) if lengths else 0,
        "terminal_transitions": int(data.terminal_t.sum()),
    }


def digest(ctrl: BehaviourController) -> str:
    """SHA-256 of what the data depend on besides the config and the code: the controller
    (``builtin:NAME`` or the file's SHA-256), part of a run's identity, so that a new file at the
    same path is a new run."""
    return hashlib.sha256(f"controller {ctrl.ident}".encode()).hexdigest()
