"""The rows the fit sees and the probe's: the logged transitions, or every action of every
dataset state (``targets.actions=all``), and Figure 1's probe states with every action. Pure."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from qmax.data import Transitions
from qmax.method.fit import split_indices
from qmax.method.networks import Normalizer, inputs
from qmax.method.rollout import Model


@dataclass(frozen=True)
class FitRows:
    """The fitted rows, their split and the network inputs."""

    rows: Transitions  # the logged transitions (N rows), or every action's (A N, action-major)
    logged: torch.Tensor | None  # all-action rows: the row of each logged transition (N,)
    train: torch.Tensor  # rows of the training part (a state's actions stay in one part)
    val: torch.Tensor  # rows of the validation part
    x_train: torch.Tensor  # (train rows, d + 1) float32 inputs [s, a] (normalised with one)
    x_val: torch.Tensor  # (validation rows, d + 1)
    normalizer: Normalizer | None


def fit_rows(
    data: Transitions,
    model: Model,
    n_actions: int,
    *,
    all_actions: bool,
    val_fraction: float,
    generator: torch.Generator,
    normalize: bool,
    gamma: float,
    head: str,
) -> FitRows:
    """The rows Q is fitted on, split once (from ``generator``: the run seed's first draw)."""
    train_idx, val_idx = split_indices(len(data), val_fraction, generator)
    if all_actions:  # every action of every state (action-major)
        rows = all_action_transitions(model, data, n_actions)
        logged = logged_rows(data, n_actions)
        train = state_rows(train_idx, len(data), n_actions)
        val = state_rows(val_idx, len(data), n_actions)
    else:
        rows, logged, train, val = data, None, train_idx, val_idx
    norm = Normalizer.of(data.s_t, rows.r_t, n_actions, gamma, head) if normalize else None
    x = inputs(rows.s_t, rows.a_t)  # (rows, d + 1) float32
    if norm is not None:  # the MLP regresses normalised targets on normalised inputs
        x = norm.inputs(x)
    return FitRows(rows, logged, train, val, x[train], x[val], norm)


def probe_transitions(model: Model, probe: torch.Tensor, n_actions: int) -> Transitions:
    """Every action from every probe state (P, d), as transitions (A P rows, action 0 first)."""
    p = len(probe)
    s_t = probe.repeat(n_actions, 1)
    a_t = torch.arange(n_actions, dtype=torch.int64).repeat_interleave(p)
    tr = model(s_t, a_t)
    return Transitions(s_t=s_t, a_t=a_t, r_t=tr.r_t, s_tp1=tr.s_tp1, terminal_t=tr.terminal_t)


def all_action_transitions(model, data: Transitions, n_actions: int) -> Transitions:
    """Every action from every dataset state (``targets.actions=all``): A N rows, action-major
    (row ``a N + n`` is action ``a`` from ``s_t[n]``). The logged action's row is the logged
    transition itself; the others' ``s_tp1``, ``r_t`` and ``terminal_t`` come from the model's
    point prediction (``model.mean``: a learned ensemble's mean)."""
    n = len(data)
    s_t = data.s_t.repeat(n_actions, 1)  # (A N, d)
    a_t = torch.arange(n_actions, dtype=torch.int64).repeat_interleave(n)  # (A N,)
    tr = model.mean(s_t, a_t)
    logged = logged_rows(data, n_actions)
    s_tp1, r_t, terminal_t = tr.s_tp1.clone(), tr.r_t.clone(), tr.terminal_t.clone()
    s_tp1[logged], r_t[logged], terminal_t[logged] = data.s_tp1, data.r_t, data.terminal_t
    return Transitions(s_t=s_t, a_t=a_t, r_t=r_t, s_tp1=s_tp1, terminal_t=terminal_t)


def logged_rows(data: Transitions, n_actions: int) -> torch.Tensor:
    """The row of each logged transition among :func:`all_action_transitions`' rows. (N,)."""
    return data.a_t * len(data) + torch.arange(len(data))


def state_rows(idx: torch.Tensor, n: int, n_actions: int) -> torch.Tensor:
    """All A rows of the dataset states ``idx`` (a state's actions stay in one part of a split)."""
    return (torch.arange(n_actions).unsqueeze(1) * n + idx.unsqueeze(0)).reshape(-1)
