"""The environments, by name: ``ENVS[name]`` is an :class:`~qmax.envs.base.Env`; a continuous
action's env is run on its grid of candidate actions (``GRIDDED``, :mod:`qmax.envs.grid`).

Adding one: a module beside these that builds an ``Env`` named ``ENV``, a line here, and a
``conf/env/<name>.yaml``. Nothing outside this package imports a particular environment.

``CONTINUOUS`` holds the environments with a continuous (box) action as Gymnasium defines them;
``GRIDDED`` their grid views, which the method runs (``get`` gives the view).
"""

from __future__ import annotations

from qmax.envs import (
    acrobot,
    cartpole,
    logged,
    lunarlander,
    mountaincar,
    mountaincar_continuous,
    pendulum,
)
from qmax.envs.base import Env, Probe
from qmax.envs.logged import NoEquationsError, from_data

ENVS: dict[str, Env] = {m.ENV.name: m.ENV for m in (cartpole, acrobot, mountaincar)}
# known only through Gymnasium (no equations: the learned model only, scored by Gymnasium)
OBSERVED: dict[str, Env] = {m.ENV.name: m.ENV for m in (lunarlander,)}
# a continuous (box) action (qmax.envs.base.Env.action_bounds): the definitions ..
CONTINUOUS: dict[str, Env] = {m.ENV.name: m.ENV for m in (pendulum, mountaincar_continuous)}
# .. and what the method runs: each on a grid of candidate actions (qmax.envs.grid)
GRIDDED: dict[str, Env] = {m.ON_GRID.name: m.ON_GRID for m in (pendulum, mountaincar_continuous)}
NONE = logged.NAME  # env=none: a user's dataset with no equations (qmax.envs.logged)
NAMES = (*ENVS, *OBSERVED, *GRIDDED, NONE)  # the `env` config group's options


def get(name: str) -> Env:
    """The environment called ``name``; a clear error naming the known ones otherwise
    (``none`` is made from the data: :func:`from_data`)."""
    if name == NONE:
        raise ValueError("env=none is defined by the dataset: build it with envs.from_data")
    try:
        return ENVS[name] if name in ENVS else GRIDDED[name] if name in GRIDDED else OBSERVED[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: known are {sorted(NAMES)}") from None


__all__ = [
    "CONTINUOUS", "ENVS", "GRIDDED", "NAMES", "NONE", "OBSERVED", "Env", "NoEquationsError", "Probe",
    "from_data", "get",
]  # fmt: skip
