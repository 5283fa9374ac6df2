"""Compiled (numba) hot loops for the paper's network: one hidden layer, true cart-pole dynamics.

The torch code in :mod:`qmax.fit`, :mod:`qmax.rollout` and :mod:`qmax.evaluate` is the
definition; these kernels compute the same things without per-op overhead:

* :func:`fit_epoch`: one epoch of mini-batch Adam on the MSE (the inner loop of ``fit.fit``);
* :func:`rollout_values_true`: Eq. 4 with the greedy policy of Q on the true equations, row by
  row, each row stopping at its own termination;
* :func:`episode_lengths_true`: the evaluator's episode lengths, the same way.

They apply to a :class:`~qmax.networks.QNetwork` with exactly one hidden layer (the paper's
5-64-1) and to :class:`~qmax.cartpole.TrueModel`; :func:`applies` says when. Arithmetic is float32
for the network (as in torch) and float64 for the dynamics; sums run in another order than
torch's BLAS, so results agree to rounding, not bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from qmax import cartpole
from qmax.networks import STATE_DIM, QNetwork

RELU, TANH = 0, 1
_ACT = {"relu": RELU, "tanh": TANH}

GRAVITY = cartpole.GRAVITY
TOTAL_MASS = cartpole.TOTAL_MASS
MASS_POLE = cartpole.MASS_POLE
HALF_LENGTH = cartpole.HALF_LENGTH
POLEMASS_LENGTH = cartpole.POLEMASS_LENGTH
FORCE_MAG = cartpole.FORCE_MAG
TAU = cartpole.TAU
X_THRESHOLD = cartpole.X_THRESHOLD
THETA_THRESHOLD = cartpole.THETA_THRESHOLD
REWARD_THETA_SCALE = cartpole.REWARD_THETA_SCALE


def applies(net: QNetwork, model: object) -> bool:
    """Whether the kernels compute this network's rollouts / evaluation on this model."""
    return len(net.hidden) == 1 and isinstance(model, cartpole.TrueModel)


def _layout(net: QNetwork) -> tuple[np.ndarray, int, int]:
    return net.flat.numpy(), net.hidden[0], _ACT[net.activation]


# -- fitting ------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=True)
def _fit_epoch(flat, grad, m, v, t, x, y, perm, batch_size, lr, beta1, beta2, eps, n_h, act):
    """One epoch over ``perm`` in mini-batches; returns Adam's step count. In place on flat/m/v."""
    n_in = x.shape[1]
    o_b1 = n_in * n_h
    o_w2 = o_b1 + n_h
    o_b2 = o_w2 + n_h
    n_par = o_b2 + 1
    w1 = flat[:o_b1].reshape(n_in, n_h)
    b1 = flat[o_b1:o_w2]
    w2 = flat[o_w2:o_b2]
    g_w1 = grad[:o_b1].reshape(n_in, n_h)
    g_w2 = grad[o_w2:o_b2]
    n = perm.shape[0]
    xb_full = np.empty((batch_size, n_in), np.float32)
    xbt_full = np.empty((n_in, batch_size), np.float32)
    h_full = np.empty((batch_size, n_h), np.float32)
    d_full = np.empty(batch_size, np.float32)
    for start in range(0, n, batch_size):
        nb = min(batch_size, n - start)
        if nb == batch_size:
            xb, xbt, h, d = xb_full, xbt_full, h_full, d_full
        else:  # the last, smaller batch
            xb = np.empty((nb, n_in), np.float32)
            xbt = np.empty((n_in, nb), np.float32)
            h = np.empty((nb, n_h), np.float32)
            d = np.empty(nb, np.float32)
        for bi in range(nb):
            r = perm[start + bi]
            for k in range(n_in):
                xb[bi, k] = x[r, k]
                xbt[k, bi] = x[r, k]
        # forward: h = act(x W1 + b1), q = h W2 + b2; d = dL/dq = 2 (q - y) / B
        np.dot(xb, w1, h)
        scale = np.float32(2.0 / nb)
        for bi in range(nb):
            q = flat[o_b2]
            for j in range(n_h):
                hj = h[bi, j] + b1[j]
                if act == 0:
                    hj = hj if hj > 0 else np.float32(0.0)
                else:
                    hj = np.float32(math.tanh(hj))
                h[bi, j] = hj
                q += hj * w2[j]
            d[bi] = (q - y[perm[start + bi]]) * scale
        # backward: dW2 = h^T d, db2 = sum d, dh = d W2^T act'(.), dW1 = x^T dh, db1 = sum dh
        np.dot(d, h, g_w2)
        grad[o_b2] = d.sum()
        for bi in range(nb):
            db = d[bi]
            for j in range(n_h):
                hj = h[bi, j]
                if act == 0:
                    h[bi, j] = db * w2[j] if hj > 0 else np.float32(0.0)
                else:
                    h[bi, j] = db * w2[j] * (np.float32(1.0) - hj * hj)
        np.dot(xbt, h, g_w1)
        for j in range(n_h):
            acc = np.float32(0.0)
            for bi in range(nb):
                acc += h[bi, j]
            grad[o_b1 + j] = acc
        # Adam, as torch.optim.Adam
        t += 1
        bc1 = 1.0 - beta1**t
        bc2_sqrt = math.sqrt(1.0 - beta2**t)
        step = lr / bc1
        for p in range(n_par):
            g = grad[p]
            m[p] += (g - m[p]) * (1.0 - beta1)
            v[p] = v[p] * beta2 + (1.0 - beta2) * g * g
            flat[p] -= step * m[p] / (math.sqrt(v[p]) / bc2_sqrt + eps)
    return t


class EpochRunner:
    """Holds Adam's state for one fit and runs epochs of it through the compiled kernel."""

    def __init__(
        self,
        net: QNetwork,
        x_train: torch.Tensor,
        y_train: torch.Tensor,
        *,
        lr,
        betas,
        eps,
        batch_size,
    ):
        self.flat, self.n_h, self.act = _layout(net)
        self.grad = np.zeros_like(self.flat)
        self.m = np.zeros_like(self.flat)
        self.v = np.zeros_like(self.flat)
        self.t = 0
        self.x = np.ascontiguousarray(x_train.numpy())
        self.y = np.ascontiguousarray(y_train.numpy())
        self.lr, self.betas, self.eps, self.batch_size = lr, betas, eps, batch_size

    def epoch(self, perm: torch.Tensor) -> None:
        self.t = _fit_epoch(
            self.flat, self.grad, self.m, self.v, self.t, self.x, self.y, perm.numpy(),
            self.batch_size, self.lr, self.betas[0], self.betas[1], self.eps, self.n_h, self.act,
        )  # fmt: skip


# -- greedy policy and dynamics, per state ------------------------------------------------------
@njit(cache=True, nogil=True, fastmath=True)
def _greedy(flat, n_h, act, x, x_dot, theta, theta_dot):
    """argmax_a Q([s, a]) for one state; ties to 0. Float32 network arithmetic."""
    n_in = STATE_DIM + 1
    o_b1 = n_in * n_h
    o_w2 = o_b1 + n_h
    s0 = np.float32(x)
    s1 = np.float32(x_dot)
    s2 = np.float32(theta)
    s3 = np.float32(theta_dot)
    q0 = np.float32(0.0)
    q1 = np.float32(0.0)
    for j in range(n_h):
        base = (
            flat[o_b1 + j]
            + s0 * flat[j]
            + s1 * flat[n_h + j]
            + s2 * flat[2 * n_h + j]
            + s3 * flat[3 * n_h + j]
        )
        h1 = base + flat[4 * n_h + j]
        if act == 0:
            h0 = base if base > 0 else np.float32(0.0)
            h1 = h1 if h1 > 0 else np.float32(0.0)
        else:
            h0 = np.float32(math.tanh(base))
            h1 = np.float32(math.tanh(h1))
        w = flat[o_w2 + j]
        q0 += h0 * w
        q1 += h1 * w
    return 1 if q1 > q0 else 0


@njit(cache=True, nogil=True)
def _step(x, x_dot, theta, theta_dot, a):
    """cartpole.step for one state (the same expressions, float64)."""
    force = FORCE_MAG if a == 1 else -FORCE_MAG
    costheta = math.cos(theta)
    sintheta = math.sin(theta)
    temp = (force + POLEMASS_LENGTH * (theta_dot * theta_dot) * sintheta) / TOTAL_MASS
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * (costheta * costheta) / TOTAL_MASS)
    )
    xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
    return x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc


@njit(cache=True, nogil=True)
def _rollout_true(flat, n_h, act, s, horizon, gamma):
    n = s.shape[0]
    out = np.zeros(n, np.float64)
    for r in range(n):
        x, x_dot, theta, theta_dot = s[r, 0], s[r, 1], s[r, 2], s[r, 3]
        value = 0.0
        discount = 1.0
        for _ in range(horizon):
            a = _greedy(flat, n_h, act, x, x_dot, theta, theta_dot)
            x, x_dot, theta, theta_dot = _step(x, x_dot, theta, theta_dot, a)
            xs = x / X_THRESHOLD
            ts = theta / REWARD_THETA_SCALE
            value += discount * ((2.0 - xs * xs - ts * ts) / 2.0)
            discount *= gamma
            if abs(x) > X_THRESHOLD or abs(theta) > THETA_THRESHOLD:
                break
        out[r] = value
    return out


@njit(cache=True, nogil=True)
def _episode_lengths_true(flat, n_h, act, s, steps):
    n = s.shape[0]
    lengths = np.full(n, steps, np.int64)
    success = np.ones(n, np.bool_)
    for r in range(n):
        x, x_dot, theta, theta_dot = s[r, 0], s[r, 1], s[r, 2], s[r, 3]
        for t in range(1, steps + 1):
            a = _greedy(flat, n_h, act, x, x_dot, theta, theta_dot)
            x, x_dot, theta, theta_dot = _step(x, x_dot, theta, theta_dot, a)
            if abs(x) > X_THRESHOLD or abs(theta) > THETA_THRESHOLD:
                lengths[r] = t
                success[r] = False
                break
    return lengths, success


def rollout_values_true(
    net: QNetwork, s_0: torch.Tensor, horizon: int, gamma: float
) -> torch.Tensor:
    """``V_MB^pi(s_0)`` of ``pi = greedy(net)`` on the true equations: (N, 4) -> (N,) float64."""
    flat, n_h, act = _layout(net)
    s = np.ascontiguousarray(s_0.numpy())
    return torch.from_numpy(_rollout_true(flat, n_h, act, s, horizon, gamma))


def episode_lengths_true(
    net: QNetwork, start_states: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode lengths (capped at ``steps``) and success flags of ``greedy(net)``: (E,), (E,)."""
    flat, n_h, act = _layout(net)
    s = np.ascontiguousarray(start_states.numpy())
    lengths, success = _episode_lengths_true(flat, n_h, act, s, steps)
    return torch.from_numpy(lengths), torch.from_numpy(success)
