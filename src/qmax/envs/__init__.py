"""The environments, by name: ``ENVS[name]`` is an :class:`~qmax.envs.base.Env`.

Adding one: a module beside these that builds an ``Env`` named ``ENV``, a line here, and a
``conf/env/<name>.yaml``. Nothing outside this package imports a particular environment.
"""

from __future__ import annotations

from qmax.envs import acrobot, cartpole, mountaincar
from qmax.envs.base import Env, EquationsModel, Probe, Transition

ENVS: dict[str, Env] = {m.ENV.name: m.ENV for m in (cartpole, acrobot, mountaincar)}


def get(name: str) -> Env:
    """The environment called ``name``; a clear error naming the known ones otherwise."""
    try:
        return ENVS[name]
    except KeyError:
        raise ValueError(f"unknown env {name!r}: known are {sorted(ENVS)}") from None


__all__ = ["ENVS", "Env", "EquationsModel", "Probe", "Transition", "get"]
