"""Compiled (numba) rollouts of an actor's policy (:mod:`qmax.method.actor`) on a continuous
action's equations.

What :func:`qmax.method.rollout.rollout_values` computes on torch with the policy
``pi(s) = u(s)``, the actor's real candidate index, and the grid view's step at the interpolated
box action (:func:`qmax.envs.grid.at_index`), Eq. 4 with termination absorbing:

    V(s) = sum_{k<K} gamma^k R(s_k, b(u(s_k)), s_{k+1}),   s_{k+1} = step(s_k, b(u(s_k)))

one row at a time, each stopping at its own termination. The actor (one hidden layer) in float32, as
torch computes it: the features ``x(s)`` (:func:`qmax.method.actor.features`), ``h = act(b_0 + x
W_0)``, ``f = b_1 + h W_1``, ``u = half (1 + tanh f)``; its sums run in another order than torch's
BLAS, so the values agree with the torch path to rounding, not bit for bit (the same machine gives
the same numbers). The dynamics are the env's compiled twins at a box action
(:attr:`qmax.envs.Env.jit_box_step`, ``jit_box_reward``, ``jit_terminal``), float64; states of 2
variables (the continuous problems'). The kernel reads :mod:`qmax.compiled.interrupt`'s flag once
per row and returns early when it is set (its result then unused).

A kernel is compiled once per environment and process (a closure over the env's twins: numba
cannot cache it on disk), in about a second.

On a learned model the actor's policy is generated into :mod:`qmax.compiled.learned`'s kernels
instead of the Q-network's greedy argmax: :func:`policy_lines` (the same features and passes,
several rows at once) and :func:`box_source` (the interpolated box action of a real index, for
the env's known reward).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from qmax.compiled import interrupt, kernels
from qmax.envs import Env
from qmax.method import activations


def supported(env: Env, actor) -> bool:
    """Whether :func:`rollout_values` applies: one hidden layer, a state of 2 variables, and an
    env with box twins."""
    return len(actor.hidden) == 1 and env.state_dim == 2 and env.jit_box_step is not None


@njit(nogil=True, fastmath=False, cache=True)
def _features(a, b, periodic, shift, scale, x):
    """``x(s)`` of :func:`qmax.method.actor.features` for the state ``(a, b)``, in float32, into
    ``x``; returns it."""
    i = 0
    for j in range(2):
        v = np.float32(a if j == 0 else b)
        if periodic[j] > 0.5:
            x[i], x[i + 1] = np.cos(v), np.sin(v)
            i += 2
        else:
            x[i] = (v - shift[j]) * scale[j]
            i += 1
    return x


@functools.cache
def _kernel(step, reward, terminal):
    relu = activations.KERNEL["relu"]

    @njit(nogil=True, fastmath=False)
    def rollout(s_0, w0, b0, w1, b1, periodic, shift, scale, half, act, table, horizon, gamma,
                stop):  # fmt: skip
        n, top, n_in, n_h = s_0.shape[0], table.shape[0] - 1, w0.shape[0], b0.shape[0]
        out = np.zeros(n)
        x = np.empty(n_in, np.float32)
        one, half32 = np.float32(1.0), np.float32(half)
        for i in range(n):
            if stop[0] != 0:
                break
            a, b = s_0[i, 0], s_0[i, 1]
            value, discount = 0.0, 1.0
            for _ in range(horizon):
                x = _features(a, b, periodic, shift, scale, x)
                f = b1[0]
                for k in range(n_h):
                    z = b0[k]
                    for j in range(n_in):
                        z += x[j] * w0[j, k]
                    if act == relu:
                        z = max(z, np.float32(0.0))
                    else:
                        z = np.tanh(z)
                    f += z * w1[k, 0]
                u = np.float64(half32 * (one + np.tanh(f)))
                u = min(max(u, 0.0), float(top))
                k = min(int(np.floor(u)), top - 1)
                box = table[k] + (u - k) * (table[k + 1] - table[k])
                a_next, b_next = step(a, b, box)
                value += discount * reward(a, b, box, a_next, b_next)
                discount *= gamma
                if terminal(a_next, b_next):
                    break
                a, b = a_next, b_next
            out[i] = value
        return out

    return rollout


def rollout_values(env: Env, actor, s_0: torch.Tensor, horizon: int, gamma: float) -> torch.Tensor:
    """``V(s_0)`` of the actor's policy on ``env``'s equations (module docstring): (N, 2) ->
    (N,) float64. Only where :func:`supported`."""
    if not supported(env, actor):
        raise ValueError(f"{env.name}: no compiled actor rollout for this actor and env")
    kernel = _kernel(env.jit_box_step, env.jit_box_reward, env.jit_terminal)
    (w0, b0), (w1, b1) = zip(actor.weights, actor.biases, strict=True)
    args = (
        np.ascontiguousarray(s_0.numpy()), w0.numpy(), b0.numpy(), w1.numpy(), b1.numpy(),
        actor.periodic.numpy(), actor.shift.numpy(),
        actor.scale.numpy(), actor.half, activations.KERNEL[actor.activation],
        np.asarray(env.action_values, dtype=np.float64), horizon, gamma,
    )  # fmt: skip
    (out,) = interrupt.run([lambda stop: kernel(*args, stop)])
    return torch.from_numpy(out)


# -- the actor inside a learned model's generated kernels (qmax.compiled.learned) -------------
@dataclass(frozen=True)
class Shape:
    """What a generated kernel is specialised to of an actor: its activation's code, hidden
    units, periodic state variables (each two features: cosine, sine) and candidate count."""

    act: int
    n_h: int
    periodic: tuple[int, ...]
    n_a: int

    def tag(self) -> str:
        """A readable part of the generated module's name."""
        angles = "p" + "".join(map(str, self.periodic)) if self.periodic else ""
        return "_".join(
            p for p in ("actor", str(self.act), str(self.n_h), str(self.n_a), angles) if p
        )


def shape(actor) -> Shape:
    """:class:`Shape` of an actor of one hidden layer (:func:`supported_shape` says which)."""
    periodic = tuple(int(j) for j in torch.nonzero(actor.periodic).flatten())
    return Shape(activations.KERNEL[actor.activation], actor.hidden[0], periodic, actor.n_actions)


def supported_shape(actor) -> bool:
    """Whether :func:`policy_lines` generates this actor: one hidden layer of an activation the
    kernels have."""
    return len(actor.hidden) == 1 and actor.activation in activations.KERNEL


def inputs(actor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The generated kernels' leading arguments for ``actor``: its flat parameters (laid out as
    :func:`qmax.method.networks.layer_views`: ``W_0`` (in, H) row-major, ``b_0``, ``W_1`` (H,),
    ``b_1``) and its features' ``shift``, ``scale`` (d,), float32."""
    return actor.flat.numpy(), actor.shift.numpy(), actor.scale.numpy()


def policy_lines(d: int, shape: Shape, lanes: int) -> tuple[list[str], list[str]]:
    """Source lines of the actor's index ``u(s)`` for ``lanes`` states at once, as
    :func:`qmax.compiled.kernels.greedy_lines` gives the greedy argmax: ``setup`` once per call,
    ``step`` sets ``a{l}`` (float64, clamped into ``[0, G - 1]``) from the state ``s{l}_0 ..
    s{l}_{d-1}`` of each lane ``l``; no indentation. The features ``x(s)`` in float32
    (:func:`qmax.method.actor.features`: ``cos``, ``sin`` of a periodic variable, else ``(s_j -
    shift_j) scale_j``), ``f = b_1 + sum_j act(b_0j + sum_c x_c W_0cj) W_1j``, ``u = half (1 +
    tanh f)``: what :class:`qmax.method.actor.Actor` computes, to rounding (another order of
    the sums)."""
    n_in = d + len(shape.periodic)
    half = (shape.n_a - 1) / 2.0
    setup = [
        f"n_h = {shape.n_h}",
        f"o_b0 = {n_in} * n_h",
        "o_w1 = o_b0 + n_h",
        "actor_b1 = flat[o_w1 + n_h]",
        f"actor_half = np.float32({half!r})",
        f"actor_top = {float(shape.n_a - 1)!r}",
    ]
    step = []
    for lane in range(lanes):
        c = 0
        for k in range(d):
            v = f"np.float32(s{lane}_{k})"
            if k in shape.periodic:
                step += [f"x{lane}_{c} = np.cos({v})", f"x{lane}_{c + 1} = np.sin({v})"]
                c += 2
            else:
                step += [f"x{lane}_{c} = ({v} - shift[{k}]) * scale[{k}]"]
                c += 1
        step += [f"f{lane} = actor_b1"]
    step += ["for j in range(n_h):", "    b = flat[o_b0 + j]"]
    step += [f"    wa{c} = flat[{c} * n_h + j]" for c in range(n_in)]
    step += ["    w_out = flat[o_w1 + j]"]
    for lane in range(lanes):
        step += ["    z = " + " + ".join(["b", *(f"x{lane}_{c} * wa{c}" for c in range(n_in))])]
        step += [f"    f{lane} += ({kernels._activation(shape.act, 'z')}) * w_out"]
    for lane in range(lanes):
        step += [
            f"a{lane} = np.float64(actor_half * (np.float32(1.0) + np.tanh(f{lane})))",
            f"a{lane} = min(max(a{lane}, 0.0), actor_top)",
        ]
    return setup, step


def box_source(table) -> str:
    """Module-level source of ``box_at(u)``: the box action at the real candidate index ``u`` on
    the grid ``table`` (:func:`qmax.envs.grid.at_index`: clamped into ``[0, G - 1]``, interpolated
    between its neighbours; the table's values written exactly)."""
    values = ", ".join(repr(float(v)) for v in table)
    return (
        f"BOX_TABLE = np.array([{values}], np.float64)\n\n\n"
        f"{kernels._JIT}\n"
        "def box_at(u):\n"
        "    top = BOX_TABLE.shape[0] - 1\n"
        "    u = min(max(u, 0.0), float(top))\n"
        "    k = min(int(np.floor(u)), top - 1)\n"
        "    return BOX_TABLE[k] + (u - k) * (BOX_TABLE[k + 1] - BOX_TABLE[k])\n\n\n"
    )
