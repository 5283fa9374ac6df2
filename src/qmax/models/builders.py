"""The table from the config's ``dynamics.name`` to the builder of the rollout model ``M``/``R``
(a :class:`qmax.method.rollout.RolloutModel`).

A builder takes ``(dynamics, env, data, cache_dir, seed)``: the typed ``dynamics`` config, the
environment, the dataset, where a fitted model is cached, and the run seed (the stream of a
learned model's draws). Adding a model: its module in this package, a row in :data:`MODELS`, its
name in :data:`qmax.choices.DYNAMICS` and ``conf/dynamics/<name>.yaml``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from qmax import choices
from qmax.models import learned
from qmax.models.equations import EquationsModel


def _equations(dynamics, env, data, cache_dir, seed: int) -> EquationsModel:
    """The environment's true equations (``dynamics=equations``, the paper's)."""
    return EquationsModel(env)


def _learned(dynamics, env, data, cache_dir, seed: int) -> learned.LearnedModel:
    """An ensemble fitted on ``data`` (or read from its cache in ``cache_dir``), whose rollouts
    draw members with the run seed."""
    return learned.build(data, dynamics, cache_dir, torch.Generator().manual_seed(seed), env)


MODELS: dict[str, Callable] = {"equations": _equations, "learned": _learned}
if tuple(MODELS) != choices.DYNAMICS:
    raise ImportError("qmax.models.builders.MODELS and qmax.choices.DYNAMICS disagree")


def build(dynamics, env, data, cache_dir, seed: int):
    """The rollout model of ``dynamics.name`` (a row of :data:`MODELS`)."""
    return MODELS[dynamics.name](dynamics, env, data, cache_dir, seed)
