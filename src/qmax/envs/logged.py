"""The environment of a user's dataset when none is named (``env=none``): dimensions only.

A user's logged data need not come from an environment this project knows. ``env=none`` then
stands for "the data": the state dimension and action count are the dataset's, the state
variables are called ``s0 .. s{d-1}`` and the actions ``a0 .. a{A-1}``, and there are no
equations: the rollout model must be learned (``dynamics=learned`` with a learned reward and a
learned termination) and there is no simulator to evaluate on (``eval=none``). The Figure-1
probe sweeps ``s0`` over its range in the data, the other variables at their means. Calling
``step``, ``reward``, ``terminal`` or ``reset_states`` raises :class:`NoEquationsError`.
"""

from __future__ import annotations

import torch

from qmax import choices
from qmax.envs.base import Env, Probe

NAME = choices.NO_ENV  # env=none


class NoEquationsError(RuntimeError):
    """Something asked env=none for equations it does not have."""


def missing(env_name: str, what: str, needs: str):
    """A stand-in for an equation ``env_name`` does not have: it raises
    :class:`NoEquationsError` naming ``what`` is missing and what the run ``needs`` instead."""

    def fail(*args, **kwargs):
        raise NoEquationsError(f"env={env_name} has no {what}: the run needs {needs}")

    return fail


def _no(what: str):
    return missing(
        NAME, what,
        "dynamics=learned with dynamics.reward=learned and dynamics.termination=learned, and eval=none",
    )  # fmt: skip


def from_data(s_t: torch.Tensor, n_actions: int) -> Env:
    """The environment of a dataset with states ``s_t`` (N, d) and ``n_actions`` actions."""
    d = s_t.shape[1]
    lo, hi = float(s_t[:, 0].min()), float(s_t[:, 0].max())
    if hi <= lo:  # a constant variable: a degenerate but valid probe
        hi = lo + 1.0
    return Env(
        name=NAME,
        gym_id="",
        state_names=tuple(f"s{j}" for j in range(d)),
        action_names=tuple(f"a{j}" for j in range(n_actions)),
        success="survive",
        reward_definition="the logged r_t (learned for rollouts)",
        step=_no("transition equations (step)"),
        reward=_no("reward formula"),
        terminal=_no("termination bounds"),
        reset_states=_no("reset distribution"),
        probe=Probe(
            variable=0,
            low=lo,
            high=hi,
            fixed=tuple(float(v) for v in s_t.mean(0)),
            label="s0 (the data's range)",
        ),
        get_state=_no("Gymnasium twin"),
        set_state=_no("Gymnasium twin"),
        jit_step=None,
        jit_reward=None,
        jit_terminal=None,
        equations=False,
    )
