"""Compiled (numba) hot loops for a one-hidden-layer Q-network, on any environment's equations.

The torch code in :mod:`qmax.method.fit`, :mod:`qmax.method.rollout` and :mod:`qmax.method.evaluate` is the
definition; these kernels compute the same things without per-op overhead:

* :func:`fit_epoch_kernel` (through :class:`EpochRunner`): one epoch of mini-batch Adam on the
  MSE (the inner loop of ``fit.fit``); with the CQL term, :func:`_fit_epoch`;
* :func:`for_env`: the kernels that step an environment's compiled equations
  (:attr:`qmax.envs.Env.jit_step`, ``jit_reward``, ``jit_terminal``) under the greedy policy of
  ``Q`` (:func:`greedy_lines`), a few rows at a time, each row stopping at its own termination:

  - ``rollout(flat, shift, scale, s_0, horizon, gamma, stop)``: Eq. 4,
    ``V_MB^pi(s) = sum_{k=0}^{K-1} gamma^k R(s_k, pi(s_k), s_{k+1})``, termination absorbing
    (the reward into a terminal state counts, nothing after it);
  - ``rollout_above(flat, shift, scale, s_0, horizon, gamma, floor, reward_max, stop)``: the same
    and a flag per row: a row stops (flagged, its value left at 0) once its value cannot
    exceed ``floor[row]`` (finite) even if every later reward were ``reward_max`` (>= 0; max
    mode's running max: ``max(m, V) = m`` then);
  - ``episodes(flat, shift, scale, s_0, steps, stop)``: the evaluator's episode lengths (steps
    until termination, capped at ``steps``) and whether each episode terminated;
  - ``actions(flat, shift, scale, s)``: the greedy actions.

  ``stop`` (one uint8) is :mod:`qmax.compiled.interrupt`'s flag: the kernels run on a worker
  thread, and a signal that reaches the waiting main thread sets it; the kernel reads it once
  per step of its lanes and returns (its results then unused).

They apply to a :class:`~qmax.method.networks.QNetwork` with exactly one hidden layer (the paper's
5-64-1, either head) and to an :class:`~qmax.models.EquationsModel`; :mod:`qmax.method.backends` says when.
Arithmetic is float32 for the network (as in torch) and float64 for the dynamics.

Speed comes from specialising: the greedy policy and the fit epoch are generated as source for
the network's shape (state width, actions, hidden units, activation, head), so that a state's
inputs and each action's sum are scalars in registers and the one pass over the hidden units
vectorises (fast-math: those float32 sums run in the vector's lanes, so they agree with torch's
BLAS to rounding, not bit for bit; the same machine gives the same numbers). The generated
modules are files in :func:`kernel_dir` that import the env's jitted functions by name, so
numba caches them on disk: a process loads a kernel in well under a second instead of
compiling it (:func:`_generated` names each file by a digest of everything it depends on).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.util
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numba
import numpy as np
import torch
from numba import njit, types
from numba.extending import intrinsic

from qmax import choices
from qmax.compiled import interrupt
from qmax.envs import Env
from qmax.method import activations
from qmax.method.networks import QNetwork

RELU, TANH = (
    activations.RELU,
    activations.TANH,
)  # a kernel's ``act``: qmax.method.activations' codes
_HEAD = {name: code for code, name in enumerate(choices.HEADS)}  # a kernel's ``head``
ACTION_INPUT, PER_ACTION = _HEAD[choices.ACTION_INPUT], _HEAD[choices.PER_ACTION]


def _shape(net: QNetwork) -> tuple[int, int, int, int, int]:
    """What a generated kernel is specialised to: ``(d, n_a, act, n_h, head)``, from the network
    (its activation's and head's codes: :data:`qmax.method.activations.KERNEL`, :data:`_HEAD`)."""
    act = activations.KERNEL[net.activation]
    return net.state_dim, net.n_actions, act, net.hidden[0], _HEAD[net.head]


def _input_map(net: QNetwork) -> tuple[np.ndarray, np.ndarray]:
    """The network's input normalisation ``x' = (x - shift) * scale`` (identity without one)."""
    norm = net.normalizer
    if norm is None:
        n_in = net.state_dim + 1
        return np.zeros(n_in, np.float32), np.ones(n_in, np.float32)
    return norm.shift.numpy(), norm.scale.numpy()


# -- generated kernels -------------------------------------------------------------------------
def kernel_dir() -> Path:
    """Where generated kernel modules (and numba's cache of them) live: ``$QMAX_KERNEL_DIR``, else
    ``~/.cache/qmax/kernels`` (the system's temp folder if that cannot be made)."""
    chosen = os.environ.get("QMAX_KERNEL_DIR")
    folder = Path(chosen) if chosen else Path.home() / ".cache" / "qmax" / "kernels"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        folder = Path(tempfile.gettempdir()) / "qmax-kernels"
        folder.mkdir(parents=True, exist_ok=True)
    return folder


def _generated(name: str, source: str, depends_on: tuple[str, ...] = ()) -> ModuleType:
    """Import ``source`` as a module from a file, so that numba caches its ``cache=True``
    functions on disk like any module's: the first process compiles, the others load.

    The file's name carries a digest of the source, of this file, of the files of the modules in
    ``depends_on`` (whose functions the source imports: numba's cache does not notice when they
    change) and of numba's version, so an edit anywhere gives a new module, never a stale
    kernel. Written atomically (concurrent jobs may generate the same module)."""
    digest = hashlib.sha256(source.encode())
    for module in (__name__, *depends_on):
        digest.update(Path(importlib.import_module(module).__file__).read_bytes())
    digest.update(numba.__version__.encode())
    module_name = f"qmax_kernel_{name}_{digest.hexdigest()[:16]}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    path = kernel_dir() / f"{module_name}.py"
    if not path.exists():
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(source)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module


# The decorator of every generated kernel. error_model="numpy": a float division by zero gives
# inf / nan instead of raising, so no division carries a zero test, and loops with one (Adam's
# update) vectorise; no kernel divides by a value that can be zero, so the numbers are the same.
_JIT = '@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")'

_HEADER = """import math

import numpy as np
from numba import njit

"""


# -- fitting ------------------------------------------------------------------------------------
@intrinsic
def fma32(typingctx, a, b, c):
    """``a * b + c`` in float32 rounded once (``llvm.fma``), in every kernel and on every CPU.

    Fast-math's ``contract`` only allows the compiler to fuse ``g + a * b``; whether it does
    depends on the code around it and on the CPU: relu's ``dq * (z if z > 0 else 0)`` becomes
    ``z > 0 ? dq * z : 0``, a select between the product and its add, that the x86 back end fuses
    (a masked FMA) with AVX-512 and not with AVX2 only, so the row-by-row fit rounded its ``w2``
    gradient once on one machine and twice on another. The fit's gradient sums call this
    instead (on a CPU without FMA instructions it is a library call: slower, the same numbers)."""
    if not all(t == types.float32 for t in (a, b, c)):
        return None
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


# One Adam step of every parameter from ``grad`` (step count ``t``; ``n_par`` parameters): the
# rule of qmax.method.optim.Adam (torch.optim.Adam's), per element in float32 and fast-math, so equal to
# it to rounding. The generated epochs take these lines (fit_epoch_kernel); _fit_epoch (the CQL
# epoch, compiled as written) has the same lines, which tests/test_kernels.py checks.
ADAM_STEP = (
    "t += 1",
    "bc1 = 1.0 - beta1**t",
    "bc2_sqrt = math.sqrt(1.0 - beta2**t)",
    "step = lr / bc1",
    "for p in range(n_par):",
    "    g = grad[p]",
    "    m[p] += (g - m[p]) * (1.0 - beta1)",
    "    v[p] = v[p] * beta2 + (1.0 - beta2) * g * g",
    "    flat[p] -= step * m[p] / (math.sqrt(v[p]) / bc2_sqrt + eps)",
)


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _fit_epoch(
    flat, grad, m, v, t, x, y, perm, batch_size, lr, beta1, beta2, eps, n_h, act, cql_alpha, n_a
):
    """One epoch over ``perm`` in mini-batches; returns Adam's step count. In place on flat/m/v.

    The loss is the MSE, plus with ``cql_alpha > 0`` the discrete CQL term
    ``alpha mean_t (logsumexp_a Q(s_t, a) - Q(s_t, a_t))`` over the ``n_a`` actions: its
    gradient is ``alpha / B (softmax_a Q(s_t, .) - 1[a = a_t])`` on each action's Q-value, and an
    action ``a`` shares the logged input's pre-activation up to ``(a - a_t) W1_action``.
    ``act`` is the activation's code (:data:`RELU`, :data:`TANH`: :mod:`qmax.method.activations`,
    whose ``apply`` and ``grad_`` the branches on it compute).
    """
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
    cql = cql_alpha > 0
    z_full = np.empty((batch_size if cql else 0, n_h), np.float32)  # pre-activations (CQL)
    extra = np.zeros(n_par if cql else 0, np.float32)  # CQL gradient of the other actions
    q_a = np.empty(n_a, np.float32)
    dz_buf = np.empty(n_h, np.float32)
    a_row = n_in - 1  # the action input's row of W1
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
                if cql:
                    z_full[bi, j] = hj
                if act == 0:
                    hj = hj if hj > 0 else np.float32(0.0)
                else:
                    hj = np.float32(math.tanh(hj))
                h[bi, j] = hj
                q += hj * w2[j]
            d[bi] = (q - y[perm[start + bi]]) * scale
        if cql:
            extra[:] = 0.0
            c = np.float32(cql_alpha / nb)
            w_act = w1[a_row]
            for bi in range(nb):
                a_t = int(xb[bi, a_row])
                z_row = z_full[bi]
                # every action's Q-value from the shared pre-activation, then softmax
                for a in range(n_a):
                    shift = np.float32(a - a_t)
                    qa = flat[o_b2]
                    if act == 0:
                        for j in range(n_h):
                            qa += max(z_row[j] + shift * w_act[j], np.float32(0.0)) * w2[j]
                    else:
                        for j in range(n_h):
                            qa += np.float32(math.tanh(z_row[j] + shift * w_act[j])) * w2[j]
                    q_a[a] = qa
                top = q_a.max()
                total = np.float32(0.0)
                for a in range(n_a):
                    q_a[a] = np.float32(math.exp(q_a[a] - top))
                    total += q_a[a]
                for a in range(n_a):
                    dq = c * (q_a[a] / total)  # alpha / B * softmax
                    if a == a_t:
                        d[bi] += dq - c  # through the logged input's backward pass below
                        continue
                    shift = np.float32(a - a_t)
                    extra[o_b2] += dq
                    for j in range(n_h):
                        z = z_row[j] + shift * w_act[j]
                        if act == 0:
                            hz = z if z > 0 else np.float32(0.0)
                            dz_buf[j] = dq * w2[j] if z > 0 else np.float32(0.0)
                        else:
                            hz = np.float32(math.tanh(z))
                            dz_buf[j] = dq * w2[j] * (np.float32(1.0) - hz * hz)
                        extra[o_w2 + j] += dq * hz
                    e_b1 = extra[o_b1:o_w2]
                    for j in range(n_h):
                        e_b1[j] += dz_buf[j]
                    for k in range(n_in):
                        x_k = xb[bi, k] if k < a_row else np.float32(a)
                        e_k = extra[k * n_h : (k + 1) * n_h]
                        for j in range(n_h):
                            e_k[j] += x_k * dz_buf[j]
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
        if cql:
            for p in range(n_par):
                grad[p] += extra[p]
        # Adam, as torch.optim.Adam (qmax.method.optim.Adam): the lines of ADAM_STEP, compiled here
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


def _activation(act: int, x: str) -> str:
    """The source of ``act(x)`` in float32 (relu or tanh), for the generated kernels: the
    forward of :func:`qmax.method.activations.apply` for the activation of code ``act``
    (:data:`qmax.method.activations.KERNEL`); the fit's ``dz`` is its backward,
    :func:`qmax.method.activations.grad_`."""
    return (
        f"{x} if {x} > np.float32(0.0) else np.float32(0.0)"
        if act == RELU
        else f"np.float32(math.tanh({x}))"
    )


@functools.cache
def fit_epoch_kernel(
    n_in: int,
    n_h: int,
    act: int,
    head: int = ACTION_INPUT,
    n_a: int = 1,
    rows: int = 0,
):
    """The compiled epoch of mini-batch Adam on the MSE for a one-hidden-layer network with
    ``n_in`` input columns ``x = [s, a]`` and ``n_h`` hidden units, and its validation loss, as
    ``(epoch, mse)``: ``epoch(flat, grad, m, v, t, x, y, perm, batch_size, lr, beta1, beta2, eps)
    -> t`` and ``mse(flat, x, y) -> float`` (:func:`_mse_source`).

    Per mini-batch ``B`` of rows, each row in turn (forward, then its gradient added):

        ``z_j = b1_j + sum_k x_k W1_kj``, ``h_j = act(z_j)``, ``q = b2 + sum_j h_j w2_j``,
        ``dq = 2 (q - y) / B``  (``dL/dq`` of ``L = mean_B (q - y)^2``),
        ``g_w2 += dq h``, ``g_b2 += dq``, ``dz_j = dq w2_j act'(z_j)``,
        ``g_b1 += dz``, ``g_W1_k += x_k dz``;

    then one Adam step, as ``torch.optim.Adam``. The per-action head (``head=PER_ACTION``, ``n_a``
    outputs) sums ``k`` over the state columns only, and ``w2``, ``b2`` are the logged action's
    column ``W2_{., a}``, ``b2_a`` (``a`` = the last column of ``x``). Generated for the shape so
    that a row's inputs are scalars and each pass over ``j`` vectorises (float32, fast-math: the
    sum over ``j`` runs in the vector's lanes, so a fit agrees with torch's to rounding). With
    the action-input head, ``rows`` rows (0: :data:`FIT_ROWS`) share one pass that adds their
    gradients, in the rows' order: bit for bit the epoch of ``rows=1`` (row by row).
    """
    per_action = head == PER_ACTION
    # rows whose gradients one pass adds (the action-input head; 0: FIT_ROWS, 1: row by row)
    rows = 1 if per_action else rows or FIT_ROWS
    n_s = n_in - 1 if per_action else n_in  # the columns that are first-layer inputs
    xs = [f"x{k}" for k in range(n_s)]
    relu = act == RELU
    h = _activation(act, "zj")

    def share(suffix: str = "") -> str:
        """``z_j = b1_j + sum_k x_k W1_kj`` of the row whose inputs are ``x{k}{suffix}``."""
        terms = (f"{xk}{suffix} * flat[{k} * n_h + j]" for k, xk in enumerate(xs))
        return " + ".join(["flat[o_b1 + j]", *terms])

    def dz(dq: str, w2: str, hj: str) -> str:
        """``dz_j = dq w2_j act'(z_j)`` (relu: ``zj > 0``; tanh: ``1 - h_j^2``)."""
        if relu:
            return f"{dq} * {w2} if zj > np.float32(0.0) else np.float32(0.0)"
        return f"{dq} * {w2} * (np.float32(1.0) - {hj} * {hj})"

    def row(a: int) -> list[str]:
        """Forward and gradient of row ``r`` whose output is ``a`` (the per-action head: the
        logged action, a literal here so every offset is a constant and the loops vectorise; its
        output weights W2[:, a] come from ``w2_t``, a copy by action made per mini-batch, as W2 is
        (H, A) row-major, and their gradient is gathered in ``g2_t`` likewise)."""
        w2 = f"w2_t[{a} * n_h + j]" if per_action else "flat[o_w2 + j]"
        g2 = f"g2_t[{a} * n_h + j]" if per_action else "grad[o_w2 + j]"
        lines = [
            f"q = flat[o_b2 + {a}]",
            "for j in range(n_h):",
            f"    zj = {share()}",
            "    z[j] = zj",
        ]
        lines += [f"    q += ({h}) * {w2}", "dq = (q - y[r]) * scale"]
        lines += [f"grad[o_b2 + {a}] = add_row(grad[o_b2 + {a}], dq)"]
        lines += ["for j in range(n_h):", "    zj = z[j]"]
        lines += [f"    hj = {h}", f"    dz = {dz('dq', w2, 'hj')}"]
        lines += [
            f"    {g2} = fma32(dq, hj, {g2})",
            "    grad[o_b1 + j] = add_row(grad[o_b1 + j], dz)",
        ]
        lines += [
            f"    grad[{k} * n_h + j] = fma32({xk}, dz, grad[{k} * n_h + j])"
            for k, xk in enumerate(xs)
        ]
        return lines

    def fused(rows_n: int) -> list[str]:
        """``rows_n`` rows of the batch at once (the action-input head): each row's forward is
        the single row's loop, then one pass over ``j`` adds every row's gradient to each
        parameter, row after row, through ``fma_rows`` / ``add_rows``
        (``((g + a_0 b_0) + a_1 b_1) + ...``, each product fused into its add by :func:`fma32`,
        as the single row's ``fma32(a, b, g)``; the adds unfused, in IEEE order): the same sums in
        the same order, so the same numbers on any CPU, with a quarter of the loads and stores
        of the gradient."""
        lines = []
        for t in range(rows_n):
            lines += [f"r_{t} = perm[start + bi + {t}]"]
            lines += [f"{xk}_{t} = x[r_{t}, {k}]" for k, xk in enumerate(xs)]
            lines += [f"q_{t} = flat[o_b2]", "for j in range(n_h):", f"    zj = {share(f'_{t}')}"]
            lines += [f"    z_{t}[j] = zj", f"    q_{t} += ({h}) * flat[o_w2 + j]"]
            lines += [f"dq_{t} = (q_{t} - y[r_{t}]) * scale"]
        each = lambda fmt: ", ".join(fmt.format(t=t) for t in range(rows_n))  # noqa: E731
        lines += [f"grad[o_b2] = add_rows(grad[o_b2], {each('dq_{t}')})"]
        lines += ["for j in range(n_h):", "    w2j = flat[o_w2 + j]"]
        for t in range(rows_n):
            lines += [
                f"    zj = z_{t}[j]",
                f"    h_{t} = {h}",
                f"    d_{t} = {dz(f'dq_{t}', 'w2j', f'h_{t}')}",
            ]
        lines += [f"    grad[o_w2 + j] = fma_rows(grad[o_w2 + j], {each('dq_{t}, h_{t}')})"]
        lines += [f"    grad[o_b1 + j] = add_rows(grad[o_b1 + j], {each('d_{t}')})"]
        lines += [
            f"    grad[{k} * n_h + j] = fma_rows(grad[{k} * n_h + j], {each(xk + '_{t}, d_{t}')})"
            for k, xk in enumerate(xs)
        ]
        return lines

    if per_action:  # branch on the logged action (the last one takes any other value)
        row_lines = []
        for a in range(n_a):
            test = "if" if a == 0 else "elif"
            row_lines += [f"{test} a == {a}:" if a < n_a - 1 else "else:", *_indent(row(a), 4)]
        row_lines = [f"a = int(x[r, {n_s}])", *row_lines]
        transpose = [
            f"for a in range({n_a}):",
            "    for j in range(n_h):",
            f"        w2_t[a * n_h + j] = flat[o_w2 + j * {n_a} + a]",
            "        g2_t[a * n_h + j] = np.float32(0.0)",
        ]
        untranspose = [
            f"for a in range({n_a}):",
            "    for j in range(n_h):",
            f"        grad[o_w2 + j * {n_a} + a] = g2_t[a * n_h + j]",
        ]
    else:
        row_lines, transpose, untranspose = row(0), [], []
    body = [
        "def epoch(flat, grad, m, v, t, x, y, perm, batch_size, lr, beta1, beta2, eps):",
        f"    n_h = {n_h}",
        f"    o_b1 = {n_s} * n_h",
        "    o_w2 = o_b1 + n_h",
        f"    o_b2 = o_w2 + n_h * {n_a if per_action else 1}",
        f"    n_par = o_b2 + {n_a if per_action else 1}",
        "    z = np.empty(n_h, np.float32)",
        *(f"    z_{t} = np.empty(n_h, np.float32)" for t in range(rows if rows > 1 else 0)),
        f"    w2_t = np.empty({n_a if per_action else 0} * n_h, np.float32)",
        f"    g2_t = np.empty({n_a if per_action else 0} * n_h, np.float32)",
        "    n = perm.shape[0]",
        "    for start in range(0, n, batch_size):",
        "        nb = min(batch_size, n - start)",
        "        scale = np.float32(2.0 / nb)",
        "        for p in range(n_par):",
        "            grad[p] = np.float32(0.0)",
        *_indent(transpose, 8),
        *(
            [f"        for bi in range(0, nb - {rows - 1}, {rows}):"]
            + _indent(fused(rows), 12)
            + [f"        for bi in range(nb - nb % {rows}, nb):"]
            if rows > 1
            else ["        for bi in range(nb):"]
        ),
        "            r = perm[start + bi]",
        *(f"            {xk} = x[r, {k}]" for k, xk in enumerate(xs)),
        *_indent(row_lines, 12),
        *_indent(untranspose, 8),
        *_indent(ADAM_STEP, 8),
        "    return t",
    ]
    source = (
        _HEADER
        + "from qmax.compiled.kernels import fma32\n\n"
        + _rows_helpers(1)
        + (_rows_helpers(rows) if rows > 1 else "")
        + "\n"
        + _JIT
        + "\n"
        + "\n".join(body)
        + "\n\n\n"
        + _mse_source(n_s, n_h, act, per_action, n_a)
    )
    module = _generated(f"fit_{n_in}_{n_h}_{act}_{head}_{n_a}_{rows}", source)
    return module.epoch, module.mse


FIT_ROWS = 4  # rows of a mini-batch whose gradients one pass adds (2-8 measured: 4, 1.8x)


def _rows_helpers(n: int) -> str:
    """``fma_rows(g, a_0, b_0, ..)`` = ``((g + a_0 b_0) + a_1 b_1) + ..`` with each product fused
    into its add (:func:`fma32`) and nothing reordered, and ``add_rows(g, a_0, ..)`` =
    ``(g + a_0) + a_1 ..`` in IEEE order (no fast-math: nothing fused into the adds): the single
    row's ``fma32(a, b, g)`` / ``add_row(g, a)``, ``n`` rows in turn. ``n = 1``: ``add_row`` of
    the row-by-row code (and no ``fma_rows``: that code calls ``fma32``)."""
    terms = ", ".join(f"a{i}" for i in range(n))
    add = "(" * (n - 1) + "g + " + ") + ".join(f"a{i}" for i in range(n))
    fma = "g"
    for i in range(n):
        fma = f"fma32(a{i}, b{i}, {fma})"
    pairs = ", ".join(f"a{i}, b{i}" for i in range(n))
    helpers = "\n@njit(cache=True, nogil=True, fastmath=False)\n"
    helpers += f"def add_row{'' if n == 1 else 's'}(g, {terms}):\n    return {add}\n\n"
    if n > 1:
        helpers += "\n@njit(cache=True, nogil=True, fastmath=False)\n"
        helpers += f"def fma_rows(g, {pairs}):\n    return {fma}\n\n"
    return helpers


def _mse_source(n_s: int, n_h: int, act: int, per_action: bool, n_a: int) -> str:
    """``mse(flat, x, y) -> mean_r (Q(x_r) - y_r)^2``: the fit's validation loss, as torch's
    ``mse_loss`` of the network (float32 errors; their squares summed in float64). Four rows go
    through each pass over the hidden units, so their sums' latencies overlap."""
    lanes = 4
    w2 = "o_w2 + j * {n_a} + a{l}" if per_action else "o_w2 + j"
    lines = [
        _JIT,
        "def mse(flat, x, y):",
        f"    n_h = {n_h}",
        f"    o_b1 = {n_s} * n_h",
        "    o_w2 = o_b1 + n_h",
        f"    o_b2 = o_w2 + n_h * {n_a if per_action else 1}",
        "    n = x.shape[0]",
        "    total = 0.0",
        f"    for start in range(0, n, {lanes}):",
    ]
    for lane in range(lanes):  # a lane past the end repeats the last row, and is not counted
        lines += [f"        r{lane} = min(start + {lane}, n - 1)"]
        lines += [f"        x{lane}_{k} = x[r{lane}, {k}]" for k in range(n_s)]
        a = f"int(x[r{lane}, {n_s}])" if per_action else "0"
        lines += [f"        a{lane} = {a}", f"        q{lane} = flat[o_b2 + a{lane}]"]
    lines += ["        for j in range(n_h):", "            b = flat[o_b1 + j]"]
    lines += [f"            u{k} = flat[{k} * n_h + j]" for k in range(n_s)]
    for lane in range(lanes):
        z = " + ".join(["b", *(f"x{lane}_{k} * u{k}" for k in range(n_s))])
        lines += [
            f"            z = {z}",
            f"            q{lane} += ({_activation(act, 'z')}) * flat[{w2.format(n_a=n_a, l=lane)}]",
        ]
    for lane in range(lanes):
        lines += [
            f"        if start + {lane} < n:",
            f"            e = np.float64(q{lane} - y[r{lane}])",
            "            total += e * e",
        ]
    lines += ["    return total / n if n > 0 else 0.0"]
    return "\n".join(lines) + "\n"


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
        cql_alpha: float = 0.0,
    ):
        _, self.n_a, self.act, self.n_h, self.head = _shape(net)
        self.flat = net.flat.numpy()
        if self.head == PER_ACTION and cql_alpha > 0:
            raise ValueError("the compiled CQL fit has the action-input head only")
        self.cql_alpha = cql_alpha
        self.grad = np.zeros_like(self.flat)
        self.m = np.zeros_like(self.flat)
        self.v = np.zeros_like(self.flat)
        self.t = 0
        self.x = np.ascontiguousarray(x_train.numpy())
        self.y = np.ascontiguousarray(y_train.numpy())
        self.lr, self.betas, self.eps, self.batch_size = lr, betas, eps, batch_size

    def _kernels(self):
        return fit_epoch_kernel(
            self.x.shape[1], self.n_h, self.act, self.head,
            self.n_a if self.head == PER_ACTION else 1,
        )  # fmt: skip

    def mse(self, x: np.ndarray, y: np.ndarray) -> float:
        """The MSE of the network's current parameters on ``x`` (N, n_in), ``y`` (N,), compiled."""
        return self._kernels()[1](self.flat, x, y)

    def epoch(self, perm: torch.Tensor) -> None:
        if self.cql_alpha == 0:
            self.t = self._kernels()[0](
                self.flat, self.grad, self.m, self.v, self.t, self.x, self.y, perm.numpy(),
                self.batch_size, self.lr, self.betas[0], self.betas[1], self.eps,
            )  # fmt: skip
            return
        self.t = _fit_epoch(
            self.flat, self.grad, self.m, self.v, self.t, self.x, self.y, perm.numpy(),
            self.batch_size, self.lr, self.betas[0], self.betas[1], self.eps, self.n_h, self.act,
            self.cql_alpha, self.n_a,
        )  # fmt: skip


# -- greedy policy, per state ------------------------------------------------------------------
LANES = 4  # rows a rollout / episode kernel advances together (4 measured fastest of 1-8)


def greedy_lines(
    d: int,
    n_a: int,
    act: int,
    n_h: int,
    head: int = ACTION_INPUT,
    lanes: int = 1,
    identity: bool = False,
) -> tuple[list[str], list[str]]:
    """Source lines of the compiled ``argmax_a Q([s, a])`` for ``lanes`` states at once, as
    ``(setup, step)``: ``setup`` once per kernel call (constants of the network), ``step`` sets
    ``a{l}`` from the state ``s{l}_0 .. s{l}_{d-1}`` (float64 scalars) of each lane ``l``; ties
    go to the lowest action. Both without indentation.

    The inputs are normalised as ``x_k = (s_k - shift_k) scale_k`` (shift 0, scale 1: exactly the
    raw inputs) and the action's input is ``f_a = (a - shift_d) scale_d``; ``identity=True`` (a
    network without a normaliser) writes ``x_k = s_k``, ``f_a = a`` as constants, so that the
    compiler drops the ``0 W1_dj`` and ``1 W1_dj`` products: the same numbers. One pass over the
    hidden units ``j`` computes, with the state's share of unit ``j``
    ``z_j = b1_j + sum_k x_k W1_kj``,

        ``Q(s, a) = sum_j act(z_j + f_a W1_dj) w2_j``   for every action (and lane) at once

    (the output bias is left out: it does not move the argmax, nor does a normaliser's positive
    output scale). The per-action head (``head=PER_ACTION``) has no action input:
    ``Q(s, a) = b2_a + sum_j act(z_j) W2_ja``. Float32 arithmetic, as the torch network. The
    inputs and the sums are scalars (registers), not arrays: the pass over ``j`` then vectorises
    (fast-math: the sums over ``j`` run in the vector's lanes, so they agree with torch to
    rounding, not bit for bit), and the lanes' independent sums keep the core busy while one
    lane's reduction or environment step waits on its latency. Within a kernel every lane runs
    the same code, so a row's result does not depend on its lane (tests/test_kernels.py checks
    it); a kernel of another shape or lane count may be vectorised in another order.
    """
    n_in = d + 1 if head == ACTION_INPUT else d
    setup = [f"n_h = {n_h}", f"o_b1 = {n_in} * n_h", "o_w2 = o_b1 + n_h"]
    if head == ACTION_INPUT and identity:
        setup += [f"f{a} = np.float32({a})" for a in range(n_a)]
    elif head == ACTION_INPUT:
        setup += [f"f{a} = (np.float32({a}) - shift[{d}]) * scale[{d}]" for a in range(n_a)]
    else:  # the output biases b2_a count here: they differ between actions; W2 (H, A) is
        # row-major, so its columns are copied out once (a column read in place strides by A)
        setup += [f"b2_{a} = flat[o_w2 + n_h * {n_a} + {a}]" for a in range(n_a)]
        setup += [f"w2_t = np.empty({n_a} * n_h, np.float32)", f"for a in range({n_a}):",
                  "    for j in range(n_h):", f"        w2_t[a * n_h + j] = flat[o_w2 + j * {n_a} + a]"]  # fmt: skip
    step = []
    for lane in range(lanes):
        step += [
            f"x{lane}_{k} = np.float32(s{lane}_{k})"
            if identity
            else f"x{lane}_{k} = (np.float32(s{lane}_{k}) - shift[{k}]) * scale[{k}]"
            for k in range(d)
        ]
        init = "np.float32(0.0)" if head == ACTION_INPUT else "b2_{a}"
        step += [f"q{lane}_{a} = " + init.format(a=a) for a in range(n_a)]
    step += ["for j in range(n_h):", "    b = flat[o_b1 + j]"]
    step += [f"    u{k} = flat[{k} * n_h + j]" for k in range(d)]
    if head == ACTION_INPUT:
        step += [f"    w_a = flat[{d} * n_h + j]", "    w_out = flat[o_w2 + j]"]
    else:
        step += [f"    w_out{a} = w2_t[{a} * n_h + j]" for a in range(n_a)]
    for lane in range(lanes):
        step += ["    z = " + " + ".join(["b", *(f"x{lane}_{k} * u{k}" for k in range(d))])]
        if head == ACTION_INPUT:
            for a in range(n_a):
                if act == RELU:
                    step += [
                        f"    v = z + f{a} * w_a",
                        f"    q{lane}_{a} += ({_activation(act, 'v')}) * w_out",
                    ]
                else:
                    step += [f"    q{lane}_{a} += {_activation(act, f'z + f{a} * w_a')} * w_out"]
        else:
            step += [f"    h = {_activation(act, 'z')}"]
            step += [f"    q{lane}_{a} += h * w_out{a}" for a in range(n_a)]
    for lane in range(lanes):
        step += [f"a{lane} = 0", f"best = q{lane}_0"]
        for a in range(1, n_a):
            step += [f"if q{lane}_{a} > best:", f"    a{lane} = {a}", f"    best = q{lane}_{a}"]
    return setup, step


@dataclass(frozen=True)
class EnvKernels:
    """The compiled rollout and episode kernels of one environment (see the module docstring)."""

    rollout: object
    rollout_above: object  # rollout, and which rows stopped where they could not exceed a floor
    episodes: object
    actions: object  # greedy(net) on a batch of states


@njit(cache=True, nogil=True, fastmath=False)
def _discounted_sum(value, discount, r):
    """``value + discount r`` in plain IEEE arithmetic (the kernels calling it are fast-math)."""
    return value + discount * r


@njit(cache=True, nogil=True, fastmath=False)
def _product(a, b):
    """``a b`` in plain IEEE arithmetic (no fast-math reassociation across iterations)."""
    return a * b


# tail[t] = gamma^t + ... + gamma^(K-1), the discounts by the rollout's own product (the
# kernels with a floor: the most the rewards from step t on can add, per unit of their bound)
TAIL_LINES = (
    "tail = np.zeros(max(horizon, 0) + 1, np.float64)",
    "disc = np.ones(max(horizon, 0), np.float64)",
    "for k in range(1, horizon):",
    "    disc[k] = product(disc[k - 1], gamma)",
    "for k in range(horizon - 1, -1, -1):",
    "    tail[k] = tail[k + 1] + disc[k]",
)


def below_floor(value: str, bound: str, tail: str, floor: str) -> str:
    """The source of "``value`` cannot exceed ``floor`` even if every later reward were
    ``bound``": ``value + bound tail < floor``, less a margin for the sums' rounding."""
    return f"{value} + {bound} * {tail} < {floor} - 1e-9 * (1.0 + abs({floor}))"


ROLLOUT_FRESH = ("v{l} = 0.0", "g{l} = 1.0")  # a rollout lane's value and discount, per new row


def _indent(lines: Sequence[str], n: int) -> list[str]:
    return [" " * n + line for line in lines]


def env_kernels_source(
    d: int,
    n_a: int,
    act: int,
    n_h: int,
    head: int = ACTION_INPUT,
    lanes: int = LANES,
    identity: bool = False,
    prepared: bool = False,
) -> str:
    """The source of ``rollout``, ``episodes`` and ``actions`` (see :func:`for_env`), calling the
    names ``step``, ``reward``, ``terminal`` (the env's twins) and ``discounted_sum``, ``product``;
    with ``prepared``, also ``prepare``, and ``step`` is the env's ``step_prepared``: every lane's
    ``p{l} = prepare(s{l})`` comes before the greedy pass (the env's libm calls together, outside
    the vector code; 1.07x on cart-pole), and the step takes it. ``identity``: see
    :func:`greedy_lines`.

    ``rollout`` and ``episodes`` advance ``lanes`` rows together: lane ``l`` holds row ``r{l}``
    (``-1``: idle), its state ``s{l}_k``, its step count ``t{l}`` and (rollout) its value and
    discount, all scalars. One step computes the greedy actions of every lane in one pass over
    the hidden units (:func:`greedy_lines`), then steps each busy lane; a lane whose row ends
    (terminal, or at the horizon) writes the row's result and takes the next row. So every row
    goes through exactly the operations of a row-by-row loop, in the same order: the lanes only
    interleave independent rows (which hides each step's latency: the pole's sin/cos and
    divisions, the greedy sum's reduction).
    """
    setup, greedy = greedy_lines(d, n_a, act, n_h, head, lanes, identity)

    def state(lane: int, prefix: str = "s") -> str:
        return ", ".join(f"{prefix}{lane}_{k}" for k in range(d))

    def step_call(lane: int) -> str:
        """The lane's next state ``n{l}_k`` from the env's step (a 1-tuple unpacks with a comma)."""
        comma = "," if d == 1 else ""
        extra = f", p{lane}" if prepared else ""
        return f"{state(lane, 'n')}{comma} = step({state(lane)}, a{lane}{extra})"

    def take(lane: int, fresh: list[str]) -> list[str]:
        """Lane ``lane`` takes row ``nxt``, or goes idle when none is left."""
        return [
            "if nxt < n:",
            *(f"    s{lane}_{k} = s_0[nxt, {k}]" for k in range(d)),
            f"    r{lane} = nxt",
            f"    t{lane} = 0",
            *(f"    {x}" for x in fresh),
            "    nxt += 1",
            "else:",
            f"    r{lane} = -1",
            "    live -= 1",
        ]

    def kernel(name, args, result, returns, empty, fresh, advance) -> list[str]:
        """``fresh``: what a lane resets when it takes a row (besides its state, row, count)."""
        lines = [
            _JIT,
            f"def {name}(flat, shift, scale, s_0, {args}, stop):",
            "    n = s_0.shape[0]",
            *_indent(result, 4),
            f"    if n == 0 or {empty}:",
            f"        return {returns}",
            *_indent(setup, 4),
            "    nxt = 0",
            f"    live = {lanes}",
        ]
        for lane in range(lanes):
            reset = [v.format(l=lane) for v in fresh]
            lines += _indent([*(f"s{lane}_{k} = 0.0" for k in range(d)), f"t{lane} = 0", *reset], 4)
            lines += _indent(take(lane, reset), 4)
        # interrupt.run's flag, read once per step of the lanes: a signal ends the call at once
        lines += ["    while live > 0:", "        if stop[0] != 0:", "            break"]
        if prepared:  # idle lanes too: their (stale) state costs a call, not a branch
            lines += [f"        p{lane} = prepare({state(lane)})" for lane in range(lanes)]
        lines += _indent(greedy, 8)
        for lane in range(lanes):
            lines += [f"        if r{lane} >= 0:", *_indent(advance(lane), 12)]
        lines += [f"    return {returns}"]
        return lines

    def rollout_step(lane: int, floor: bool = False) -> list[str]:
        # V_MB = sum_k gamma^k R(s_k, a_k, s_{k+1}), the sum and the discount in IEEE arithmetic;
        # with a floor (rollout_above), a row also stops once even the best rewards from here on
        # (reward_max gamma^t + ... + reward_max gamma^(K-1) = reward_max tail[t]) cannot lift
        # its value above its floor (finite: fast-math assumes no inf; the margin covers the
        # sums' rounding)
        fresh = [v.format(l=lane) for v in ROLLOUT_FRESH]
        below = below_floor(f"v{lane}", "reward_max", f"tail[t{lane}]", f"floor[r{lane}]")
        stop = [f"elif {below}:", f"    stopped[r{lane}] = True", *_indent(take(lane, fresh), 4)]
        return [
            step_call(lane),
            f"v{lane} = discounted_sum(v{lane}, g{lane}, reward({state(lane)}, a{lane}, {state(lane, 'n')}))",
            f"g{lane} = product(g{lane}, gamma)",
            f"t{lane} += 1",
            f"if terminal({state(lane, 'n')}) or t{lane} == horizon:",
            f"    out[r{lane}] = v{lane}",
            *_indent(take(lane, fresh), 4),
            *(stop if floor else []),
            "else:",
            f"    {state(lane)} = {state(lane, 'n')}",
        ]  # fmt: skip

    def episode_step(lane: int) -> list[str]:
        return [
            step_call(lane),
            f"t{lane} += 1",
            f"ended = terminal({state(lane, 'n')})",
            f"if ended or t{lane} == steps:",
            "    if ended:",
            f"        lengths[r{lane}] = t{lane}",
            f"        terminated[r{lane}] = True",
            *_indent(take(lane, []), 4),
            "else:",
            f"    {state(lane)} = {state(lane, 'n')}",
        ]

    values = ["out = np.zeros(n, np.float64)"]
    rollout = kernel(
        "rollout", "horizon, gamma", values, "out", "horizon <= 0", ROLLOUT_FRESH, rollout_step,
    )  # fmt: skip
    above = [*values, "stopped = np.zeros(n, np.bool_)", *TAIL_LINES]
    rollout_above = kernel(
        "rollout_above", "horizon, gamma, floor, reward_max", above, "out, stopped", "horizon <= 0",
        ROLLOUT_FRESH, functools.partial(rollout_step, floor=True),
    )  # fmt: skip
    episodes = kernel(
        "episodes", "steps",
        ["lengths = np.full(n, steps, np.int64)", "terminated = np.zeros(n, np.bool_)"],
        "lengths, terminated", "steps <= 0", [], episode_step,
    )  # fmt: skip
    setup1, greedy1 = greedy_lines(d, n_a, act, n_h, head, 1, identity)
    actions = [
        _JIT,
        "def actions(flat, shift, scale, s):",
        "    out = np.empty(s.shape[0], np.int64)",
        *_indent(setup1, 4),
        "    for r in range(s.shape[0]):",
        *(f"        s0_{k} = s[r, {k}]" for k in range(d)),
        *_indent(greedy1, 8),
        "        out[r] = a0",
        "    return out",
    ]
    kernels = (rollout, rollout_above, episodes, actions)
    return "\n\n".join("\n".join(k) for k in kernels) + "\n"


def _import_line(fn, alias: str) -> str:
    """``from <module> import <name> as <alias>`` for a module-level jitted function."""
    py = fn.py_func
    if getattr(sys.modules[py.__module__], py.__name__, None) is not fn:
        raise ValueError(f"{py.__module__}.{py.__name__} is not a module-level jitted function")
    return f"from {py.__module__} import {py.__name__} as {alias}\n"


@functools.cache
def for_env(
    env: Env,
    act: int = RELU,
    n_h: int = 64,
    head: int = ACTION_INPUT,
    lanes: int = LANES,
    identity: bool = False,
) -> EnvKernels:
    """The kernels that run ``env``'s compiled equations under the greedy policy of a network with
    activation ``act``, ``n_h`` hidden units and head ``head`` (:func:`env_kernels_source`;
    ``identity``: the network has no input normaliser, its ``shift``, ``scale`` arguments are
    not read), generated once per shape and cached on disk by numba, on the env's
    ``jit_prepare`` / ``jit_step_prepared`` where it has them:

    * ``rollout(flat, shift, scale, s_0, horizon, gamma)``: Eq. 4, each row stopping at its own
      termination (the sum and the discount in plain IEEE arithmetic), ``lanes`` rows at a time;
    * ``episodes(flat, shift, scale, s_0, steps)``: episode lengths and termination flags;
    * ``actions(flat, shift, scale, s)``: the greedy action of each state.
    """
    prepared = env.jit_prepare is not None
    fns = {
        "step": env.jit_step_prepared if prepared else env.jit_step,
        "reward": env.jit_reward,
        "terminal": env.jit_terminal,
        **({"prepare": env.jit_prepare} if prepared else {}),
    }
    source = (
        _HEADER
        + f"from {__name__} import _discounted_sum as discounted_sum, _product as product\n"
        + "".join(_import_line(f, alias) for alias, f in fns.items())
        + "\n\n"
        + env_kernels_source(
            env.state_dim, env.n_actions, act, n_h, head, lanes, identity, prepared
        )
    )
    deps = tuple(dict.fromkeys(f.py_func.__module__ for f in fns.values()))
    module = _generated(f"{env.name}_{act}_{n_h}_{head}_{lanes}_{int(identity)}", source, deps)
    return EnvKernels(
        rollout=module.rollout,
        rollout_above=module.rollout_above,
        episodes=module.episodes,
        actions=module.actions,
    )


def _kernels(env: Env, net: QNetwork) -> tuple[EnvKernels, tuple]:
    """``env``'s kernels for ``net``'s activation and the network's leading arguments."""
    _, _, act, n_h, head = _shape(net)
    kernels = for_env(env, act, n_h, head, identity=net.normalizer is None)
    return kernels, (net.flat.numpy(), *_input_map(net))


def _interruptible(kernel, *args):
    """``kernel(*args, stop)`` through :func:`qmax.compiled.interrupt.run`: a signal ends it
    within a step of its lanes."""
    (result,) = interrupt.run([lambda stop: kernel(*args, stop)])
    return result


FLOOR_CAP = 1e300  # |floor| beyond this is clipped to it (the kernel's arithmetic stays finite)


def rollout_values(
    env: Env,
    net: QNetwork,
    s_0: torch.Tensor,
    horizon: int,
    gamma: float,
    floor: torch.Tensor | None = None,
) -> torch.Tensor:
    """``V_MB^pi(s_0)`` of ``pi = greedy(net)`` on ``env``'s equations: (N, d) -> (N,) float64.

    With ``floor`` (N,) and an env that bounds its reward (:attr:`Env.reward_max`), a row whose
    value cannot exceed its floor gives ``-inf`` as soon as that is certain (``rollout_above``):
    ``max(floor, value)`` is unchanged, and max mode's running max needs nothing else."""
    ker, args = _kernels(env, net)
    s = np.ascontiguousarray(s_0.numpy())
    if floor is None or env.reward_max is None:
        return torch.from_numpy(_interruptible(ker.rollout, *args, s, horizon, gamma))
    # the kernel is fast-math, which assumes finite numbers: no floor (-inf, nan) is -FLOOR_CAP
    low = np.nan_to_num(floor.numpy().astype(np.float64), nan=-FLOOR_CAP).clip(
        -FLOOR_CAP, FLOOR_CAP
    )
    # the rest of a row's value is at most reward_max (tail[t]) where the rewards are positive;
    # where they are not, termination may end the sum at once: at most 0
    best = max(env.reward_max, 0.0)
    out, stopped = _interruptible(ker.rollout_above, *args, s, horizon, gamma, low, best)
    out[stopped] = -np.inf
    return torch.from_numpy(out)


def episode_lengths(
    env: Env, net: QNetwork, start_states: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode lengths (capped at ``steps``) and termination flags of ``greedy(net)`` on
    ``env``'s equations: (E,) int64, (E,) bool."""
    ker, args = _kernels(env, net)
    s = np.ascontiguousarray(start_states.numpy())
    lengths, terminated = _interruptible(ker.episodes, *args, s, steps)
    return torch.from_numpy(lengths), torch.from_numpy(terminated)


def greedy_actions(env: Env, net: QNetwork, states: torch.Tensor) -> torch.Tensor:
    """``greedy(net)`` on ``states`` (N, d) as the compiled kernels compute it: (N,) int64."""
    ker, args = _kernels(env, net)
    s = np.ascontiguousarray(states.numpy(), dtype=np.float64)
    return torch.from_numpy(ker.actions(*args, s))
