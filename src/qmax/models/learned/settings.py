"""The learned model's settings, filled once from the ``dynamics`` config, and its constants."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from qmax import choices
from qmax.method import activations

log = logging.getLogger(__name__)


CACHE_FORMAT = 1
DTYPE = torch.float32  # network arithmetic; states and rewards stay float64
ACTIVATIONS = activations.MODEL  # dynamics.activation: name -> activations.Activation
REWARDS = choices.MODEL_REWARDS  # the config's choices (qmax.choices), named here as this module's
TERMINATIONS = choices.MODEL_TERMINATIONS
MEMBERS_USE = choices.MEMBERS_USE
PESSIMISM = choices.PESSIMISM
CHUNK = 2048  # rows per pass of the torch step (StepModel)


# -- settings (filled once from the config) -----------------------------------------------------
@dataclass(frozen=True)
class EnsembleSettings:
    """What the fitted ensemble depends on (all of it is in the cache key)."""

    members: int
    hidden: tuple[int, ...]
    activation: str
    lr: float
    batch_size: int
    max_epochs: int
    patience: int
    val_fraction: float
    reward: str  # known | learned: does the ensemble also predict r_t
    termination: str  # known | learned: is a termination classifier fitted too
    seed: int  # the model's split, initialisation and mini-batch order
    periodic: tuple[int, ...] = ()  # state columns taken as angles (dynamics.angles=sincos)
    weight_decay: float = 0.0  # L2 on the members' weights: w * W added to each weight's gradient
    elites: int | None = None  # keep the members with the lowest held-out error (None: all)
    loss: str = "mse"  # mse | gaussian_nll: the members' training loss (fit.py)


@dataclass(frozen=True)
class UseSettings:
    """How the fitted ensemble is used in rollouts (not part of the cache key)."""

    members_use: str  # mean | random_step | random_rollout
    pessimism: str  # none | min_members | penalty
    penalty: float  # c of pessimism=penalty
    error_horizon: int  # K of the open-loop K-step error metrics
    reward_clip: bool = True  # a learned reward clipped to the data's reward range


def settings(d, periodic: tuple[int, ...] = ()) -> tuple[EnsembleSettings, UseSettings]:
    """The learned model's settings from the typed ``dynamics`` config
    (:class:`qmax.experiment.config.DynamicsConfig`): what the cache key covers, and how it is used.
    ``periodic``: the environment's angles (:attr:`qmax.envs.Env.periodic`), taken as angles
    with ``dynamics.angles=sincos`` (null or ``raw``: as real numbers)."""
    fit = EnsembleSettings(
        members=d.members,
        hidden=tuple(d.hidden),
        activation=str(d.activation),
        lr=d.lr,
        batch_size=d.batch_size,
        max_epochs=d.max_epochs,
        patience=d.patience,
        val_fraction=d.val_fraction,
        reward=str(d.reward),
        termination=str(d.termination),
        seed=d.seed,
        periodic=tuple(periodic) if d.angles == "sincos" else (),
        weight_decay=0.0 if d.weight_decay is None else float(d.weight_decay),
        elites=d.elites,
        loss="mse" if d.loss is None else str(d.loss),
    )
    use = UseSettings(
        members_use=str(d.members_use),
        pessimism=str(d.pessimism),
        penalty=d.penalty,
        error_horizon=d.error_horizon,
        reward_clip=bool(d.reward_clip),
    )
    return fit, use
