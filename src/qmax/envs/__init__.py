"""The environments, by name: ``ENVS[name]`` is an :class:`~qmax.envs.base.Env`.

Adding one: a module beside these that builds an ``Env`` named ``ENV``, a line here, and a
``conf/env/<name>.yaml``. Nothing outside this package imports a particular environment.
"""

from __future__ import annotations

from qmax.envs import acrobot, cartpole, logged, lunarlander, mountaincar
from qmax.envs.base import Env, Probe
from qmax.envs.logged import NoEquationsError, from_data

ENVS: dict[str, Env] = {m.ENV.name: m.ENV for m in (cartpole, acrobot, mountaincar)}
# known only through Gymnasium (no equations: the learned model only, scored by Gymnasium)
OBSERVED: dict[str, Env] = {m.ENV.name: m.ENV for m in (lunarlander,)}
NONE = logged.NAME  # env=none: a user's dataset with no equations (qmax.envs.logged)
NAMES = (*ENVS, *OBSERVED, NONE)  # the `env` config group's options


def get(name: str) -> Env:
    """The environment called ``name``; a clear error naming the known ones otherwise
    (``none`` is made from the data: :func:`from_data`)."""
    if name == NONE:
        raise ValueError("env=none is defined by the dataset: build it with envs.from_data")
    try:
        return ENVS[name] if name in ENVS else OBSERVED[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: known are {sorted(NAMES)}") from None


__all__ = [
    "ENVS", "NAMES", "NONE", "OBSERVED", "Env", "NoEquationsError", "Probe", "from_data", "get",
]  # fmt: skip
