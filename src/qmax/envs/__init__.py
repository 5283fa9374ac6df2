"""The environments, by name: ``ENVS[name]`` is an :class:`~qmax.envs.base.Env`.

Adding one: a module beside these that builds an ``Env`` named ``ENV``, a line here, and a
``conf/env/<name>.yaml``. Nothing outside this package imports a particular environment.

``CONTINUOUS`` holds the environments with a continuous (box) action, apart: the method cannot
run them yet, so they are in none of ``ENVS``, ``OBSERVED`` and ``NAMES`` (no config offers them).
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
# a continuous (box) action: not runnable yet (qmax.envs.base.Env.action_bounds)
CONTINUOUS: dict[str, Env] = {m.ENV.name: m.ENV for m in (pendulum, mountaincar_continuous)}
NONE = logged.NAME  # env=none: a user's dataset with no equations (qmax.envs.logged)
NAMES = (*ENVS, *OBSERVED, NONE)  # the `env` config group's options


def get(name: str) -> Env:
    """The environment called ``name``; a clear error naming the known ones otherwise
    (``none`` is made from the data: :func:`from_data`)."""
    if name == NONE:
        raise ValueError("env=none is defined by the dataset: build it with envs.from_data")
    if name in CONTINUOUS:
        raise ValueError(
            f"env {name!r} has a continuous action, which the method cannot run yet: "
            f"qmax.envs.CONTINUOUS[{name!r}] is its definition"
        )
    try:
        return ENVS[name] if name in ENVS else OBSERVED[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: known are {sorted(NAMES)}") from None


__all__ = [
    "CONTINUOUS", "ENVS", "NAMES", "NONE", "OBSERVED", "Env", "NoEquationsError", "Probe",
    "from_data", "get",
]  # fmt: skip
