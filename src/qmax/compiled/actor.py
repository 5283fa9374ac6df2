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
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from numba import njit

from qmax.compiled import interrupt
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
