"""The compiled (numba) rollouts and episodes of a learned ensemble.

Covered: ``dynamics=learned`` in every use (``members_use=mean``, ``random_rollout`` and
``random_step``; ``pessimism=none``, ``penalty`` and ``min_members``, with which ``members_use``
is not used), with the environment's known reward and termination or learned
ones (the members' reward output, clipped to the data's range with ``dynamics.reward_clip``; the
termination classifier), under the greedy policy of a one-hidden-layer Q-network (either head,
with or without an input normaliser), or under an actor's policy of one hidden layer on a
continuous action's grid view (:mod:`qmax.compiled.actor`: its real candidate index is the
members' action input, ``a_k = u(s_k)`` below, and a known reward the env's box twin at the
interpolated action, ``R(s_k, b(a_k), s_{k+1})``). :attr:`qmax.models.learned.LearnedModel.kernels` says when for
rollouts, ``episode_kernels`` for episodes (the ensemble mean's: every use);
:mod:`qmax.method.backends` then calls :meth:`qmax.models.learned.LearnedModel.compiled_rollouts` and
:meth:`~qmax.models.learned.LearnedModel.compiled_episodes` (the episodes of ``model_survival``), which
call :func:`rollout_values` and :func:`episode_lengths` here. ``members_use=random_step`` draws
a member per row and step from torch's generator, as many as rows are live at that step: its
rollout is the torch path's loop (:func:`qmax.method.rollout.rollout_values_of`, the same draws) over
the compiled :func:`step` (the greedy action and the drawn member's step of every row).

``rollout(flat, shift, scale, w0, b0, .., x_mean, x_std, y_mean, y_std, [tw0, tb0, ..,
t_mean, t_std,] s_0, horizon, gamma, sel, penalty, r_lo, r_hi, floor, bound, use_floor, stop)``
computes Eq. 4 as :class:`qmax.models.learned.StepModel` steps:

    ``a_k = argmax_a Q(s_k, a)`` (:func:`qmax.compiled.kernels.greedy_lines`, ties to the lowest action),
    ``z_x = float32(([f(s_k), a_k] - mu_x) / sigma_x)`` (``f``: each periodic state variable as
    its sine and cosine, :func:`qmax.models.learned.angles.features`; the identity without),
    ``z = (1/E) sum_e member_e(z_x)`` (``sel < 0``), or ``z = member_sel(z_x)`` (float32; each
    member ``h <- act(h W_l + b_l)``, no activation on the last layer),
    ``s_{k+1} = s_k + (float64(z) sigma_y + mu_y)`` (the state outputs; a periodic variable then
    wrapped into ``[-pi, pi)``),
    ``r_k = R(s_k, a_k, s_{k+1})`` (the env's ``jit_reward``), or the reward output
    ``clip(float64(z_d) sigma_y,d + mu_y,d, r_lo, r_hi)``; with ``penalty > 0`` less
    ``penalty u``, ``u = mean_j std_e(z_e,j)`` over the state outputs (float32),
    ``V += gamma^k r_k``, stop after a terminal ``s_{k+1}`` (the reward into it counts): the
    env's ``jit_terminal``, or the classifier ``f(float32((s_{k+1} - t_mean) / t_std)) > 0``.

With ``use_floor`` (max mode), a row also stops once its value cannot exceed ``floor[row]`` even
if every later reward were ``bound`` (the env's :attr:`~qmax.envs.Env.reward_max`, or the data's
maximum reward ``r_hi``), flagged in ``stopped`` (its value ``-inf`` then): the running max
``max(floor, V)`` is the same. ``min_members`` and ``random_rollout`` without a penalty call the
kernel on one member's slice (:meth:`qmax.models.learned.Ensemble.member`); with a penalty (which needs
every member's output) on all members with ``sel`` the member. A module with ``spread`` keeps
every member's output for ``sel`` and ``u``; without, only their sum.

``step(flat, shift, scale, w0, b0, .., [tw0, .., t_std,] s_0, draws, penalty, r_lo, r_hi, stop)``
(in a module with ``spread`` only) takes one such step of every row on its member ``draws[row]``
and returns the next states, the rewards and the terminations.

``episodes(flat, shift, scale, w0, b0, .., [tw0, .., t_std,] s_0, steps, stop)`` takes the same steps
of the ensemble mean (the same lines; no reward) from each start state for up to ``steps``
steps and returns ``lengths`` (int64: the step ``t`` at which ``s_t`` is terminal, the terminal
step included; ``steps`` if none) and ``terminated`` (bool), as
:func:`qmax.method.evaluate.episode_lengths` on the ensemble mean does. Over thousands of steps an
episode may part from torch's by rounding (a near-tie action, a state at a bound, a classifier
logit near 0).

Rows go through in blocks of :data:`BLOCK`: all live rows of a block take one step together, so
each member layer is one matrix product (``np.dot``: BLAS ``sgemm``) over the block's live rows;
a row that terminates leaves the block (the live rows are compacted, in order). The float32
products are BLAS's, so the values agree with torch's to rounding (another summation order),
not bit for bit. The kernel is generated per shape (Q-network, member layers and activation,
the reward's and termination's sources, the classifier's layers) and cached on disk like :mod:`qmax.compiled.kernels`' (:func:`qmax.compiled.kernels._generated`).

The products run on SciPy's BLAS on one thread (:func:`_blas_threads`; OpenBLAS rounds
differently on another thread count). With ``threads`` > 1 (torch's thread count) the rows go in
ranges of whole blocks to as many threads (:func:`_call`): every block is the one of a single
call, so the numbers are the same on any thread count. A row's value may move to rounding with
the rows that share its block (BLAS blocks a short matrix differently), as torch's batched
products do.

``stop`` is :mod:`qmax.compiled.interrupt`'s flag, read once per step of a block: a signal to
the waiting main thread ends the call within one step.

SiLU is ``z / (1 + exp(-z))`` in float32 (torch's formula) with a vectorisable ``exp``
(:func:`exp32`; ``math.exp`` is a scalar libm call here: no SVML), about 1 ulp from torch's.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit, types
from numba.extending import intrinsic

from qmax.compiled import actor as actor_kernels
from qmax.compiled import interrupt, kernels
from qmax.envs import Env
from qmax.method.actor import Actor
from qmax.method.networks import QNetwork

# numba's np.dot calls SciPy's BLAS (scipy.linalg.cython_blas): without SciPy, no kernel here
AVAILABLE = importlib.util.find_spec("scipy") is not None
BLOCK = 512  # rows that step together (each member layer: one (BLOCK, in) x (in, out) product)
LANES = 4  # rows whose greedy actions one pass over the Q-network's hidden units computes


@intrinsic
def _f32_of_bits(typingctx, i):
    """The float32 whose bits are the int32 ``i`` (an LLVM ``bitcast``: it vectorises)."""
    if i != types.int32:
        return None
    sig = types.float32(types.int32)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], context.get_value_type(types.float32))

    return sig, codegen


# Cephes' expf: x = n ln2 + r (|r| <= ln2 / 2; ln2 in two parts), exp(r) by its degree-7
# polynomial, times 2^n from the exponent bits: pure float32 arithmetic, no libm call, so a loop
# of it vectorises. About 1 ulp from the correctly rounded exp on [-87, 88] (clamped there).
_LOG2E = np.float32(1.4426950408889634)
_C1, _C2 = np.float32(0.693359375), np.float32(-2.12194440e-4)
_ROUND = np.float32(12582912.0)  # 1.5 * 2^23: (t + _ROUND) - _ROUND rounds t to an integer
_P = tuple(np.float32(c) for c in (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3,
                                   4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1))  # fmt: skip


@njit(cache=True, nogil=True, fastmath=False)
def exp32(x):
    """``exp(x)`` for float32 ``x`` (the comment above), in plain IEEE order."""
    x = min(max(x, np.float32(-87.0)), np.float32(88.0))
    n = (x * _LOG2E + _ROUND) - _ROUND
    r = (x - n * _C1) - n * _C2
    p = _P[0]
    p = p * r + _P[1]
    p = p * r + _P[2]
    p = p * r + _P[3]
    p = p * r + _P[4]
    p = p * r + _P[5]
    e = p * (r * r) + r + np.float32(1.0)
    return e * _f32_of_bits(np.int32((np.int32(n) + np.int32(127)) << np.int32(23)))


@njit(cache=True, nogil=True, fastmath=False)
def silu32(x):
    """``silu(x) = x / (1 + exp(-x))`` in float32 (torch's formula) with :func:`exp32`."""
    return x / (np.float32(1.0) + exp32(-x))


def _member_activation(name: str, x: str) -> str:
    """The source of ``act(x)`` in float32 for a member's hidden layer."""
    if name == "relu":
        return f"{x} if {x} > np.float32(0.0) else np.float32(0.0)"
    if name == "tanh":
        return f"np.float32(math.tanh({x}))"
    if name == "silu":
        return f"silu({x})"
    raise ValueError(f"no compiled member activation {name!r}")


KNOWN, LEARNED = "known", "learned"  # where a kernel's reward and termination come from


@dataclass(frozen=True)
class Spec:
    """What a generated module is specialised to besides the Q-network's shape: the members'
    layer sizes ``(d + P + 1, h_1, .., out)`` (``P`` periodic state variables, each two inputs)
    and activation ``m_act``; where the reward and the
    termination come from (``known``: the env's twins; ``learned``: the members' reward output,
    and the classifier of layer sizes ``t_sizes = (d + P, h_1, .., 1)`` and activation ``t_act``);
    and ``spread``: the step keeps every member's output, for a chosen member (``sel``) and the
    disagreement ``u`` of ``pessimism=penalty``, instead of only their sum."""

    sizes: tuple[int, ...]
    m_act: str
    reward: str = KNOWN
    termination: str = KNOWN
    t_sizes: tuple[int, ...] = ()
    t_act: str = ""
    spread: bool = False
    periodic: tuple[int, ...] = ()  # state columns taken as (sin, cos) and wrapped

    def tag(self) -> str:
        """A readable part of the generated module's name."""
        term = "k" if self.termination == KNOWN else "l" + "x".join(map(str, self.t_sizes))
        parts = (self.m_act, "x".join(map(str, self.sizes)), self.reward[0], term, self.t_act)
        angles = "p" + "".join(map(str, self.periodic)) if self.periodic else ""
        return "_".join(p for p in (*parts, "spread" if self.spread else "", angles) if p)


def _feature_lines(out: str, src: str, mean: str, std: str, d: int, periodic) -> list[str]:
    """Row ``i``'s standardised state input ``out[i, :]`` from ``src[i, :]``: each column
    ``(x - mean) / std`` in float32, a periodic column ``j`` as ``sin``, then ``cos``, in its
    place (:func:`qmax.models.learned.angles.features`)."""
    lines, c = [], 0
    for j in range(d):
        values = (
            [f"math.sin({src}[i, {j}])", f"math.cos({src}[i, {j}])"]
            if j in periodic
            else [f"{src}[i, {j}]"]
        )
        for v in values:
            lines.append(
                f"                {out}[i, {c}] = np.float32(({v} - {mean}[{c}]) / {std}[{c}])"
            )
            c += 1
    return lines


def _mlp_lines(
    x: str, prefix: str, w: str, b: str, sizes: tuple[int, ...], act: str, member: str, last: str
) -> list[str]:
    """The ``m`` rows of ``x`` through one member (index ``member``) of the MLP with weights
    ``{w}0, {w}1, ..`` and biases ``{b}0, ..``: each layer one product (``np.dot``) into
    ``{prefix}1, {prefix}2, ..``, then the bias and (hidden layers) the activation row by row;
    ``last`` consumes each output of the last layer (a format of ``h``: the product, ``bias``)."""
    layers = len(sizes) - 1
    lines, prev = [], x
    for layer in range(layers):
        cur = f"{prefix}{layer + 1}"
        bias = f"{b}{layer}[{member}, j]"
        lines += [
            f"np.dot({prev}[:m], {w}{layer}[{member}], {cur}[:m])",
            "for i in range(m):",
            f"    for j in range({sizes[layer + 1]}):",
        ]
        if layer < layers - 1:
            lines += [
                f"        v = {cur}[i, j] + {bias}",
                f"        {cur}[i, j] = {_member_activation(act, 'v')}",
            ]
        else:
            lines += ["        " + last.format(h=f"{cur}[i, j]", bias=bias)]
        prev = cur
    return lines


def learned_source(
    d: int,
    n_a: int,
    q_act: int,
    q_n_h: int,
    q_head: int,
    identity: bool,
    spec: Spec,
    block: int = BLOCK,
    lanes: int = LANES,
    actor: actor_kernels.Shape | None = None,
) -> str:
    """The source of ``rollout`` and ``episodes`` (module docstring) for a Q-network of shape
    ``(d, n_a, q_act, q_n_h, q_head)`` (``identity``: no input normaliser;
    :func:`qmax.compiled.kernels.greedy_lines`) and the members and sources of ``spec``; it calls the
    names ``reward`` and ``terminal`` (the env's twins, where known), ``discounted_sum`` and
    ``product``. Both kernels take one step of a block's live rows by the same lines
    (:func:`_step_lines`). With ``actor`` (:mod:`qmax.compiled.actor`) the policy is the actor's
    real candidate index instead of the greedy argmax (``flat, shift, scale`` are the actor's;
    the ``q_*`` unused): the actions ``A`` are float64, the members take the index as their
    action input, and a known reward is the env's at the box action ``box_at(A[i])`` (the
    names ``reward`` and ``box_at``)."""
    sizes = spec.sizes
    layers = len(sizes) - 1
    learned_reward, learned_term = spec.reward == LEARNED, spec.termination == LEARNED
    if actor is None:
        setup, greedy = kernels.greedy_lines(d, n_a, q_act, q_n_h, q_head, lanes, identity)
    else:
        setup, greedy = actor_kernels.policy_lines(d, actor, lanes)
    params = ", ".join(f"w{i}, b{i}" for i in range(layers))
    t_layers = len(spec.t_sizes) - 1
    t_params = (
        "".join(f"tw{i}, tb{i}, " for i in range(t_layers)) + "t_mean, t_std, " * learned_term
    )
    st = lambda p: ", ".join(f"{p}{k}" for k in range(d))  # noqa: E731
    read = [
        *(f"                s{k} = S[i, {k}]" for k in range(d)),
        *(f"                n{k} = NS[i, {k}]" for k in range(d)),
    ]
    ends = f"T{t_layers}[i, 0] > np.float32(0.0)" if learned_term else f"terminal({st('n')})"

    def head(name: str, args: str, result: list[str], returns: str, empty: str) -> list[str]:
        """The kernel's start: its result, the work arrays, a block's live rows ``S``, ``R``
        (their rows of ``s_0``), (``rollout``) their values ``V`` and (``step``) their drawn
        members ``D``."""
        value = name == "rollout"
        rewards = name != "episodes"  # the kernels that compute rewards
        drawn = name == "step"
        work = [
            f"S = np.empty(({block}, {d}), np.float64)",
            f"NS = np.empty(({block}, {d}), np.float64)",
            *([f"V = np.empty({block}, np.float64)"] if value else []),
            *([f"RW = np.empty({block}, np.float64)"] if rewards and learned_reward else []),
            *([f"U = np.empty({block}, np.float64)"] if rewards and spec.spread else []),
            f"R = np.empty({block}, np.int64)",
            *([f"D = np.empty({block}, np.int64)"] if drawn else []),
            f"A = np.empty({block}, np.{'int64' if actor is None else 'float64'})",
            f"X = np.empty(({block}, {sizes[0]}), np.float32)",
            *(f"H{i} = np.empty(({block}, {sizes[i]}), np.float32)" for i in range(1, layers + 1)),
            f"Z = np.empty(({block}, {sizes[-1]}), np.float32)",
            *([f"ZE = np.empty((n_e, {block}, {sizes[-1]}), np.float32)"] if spec.spread else []),
            *([f"TX = np.empty(({block}, {spec.t_sizes[0]}), np.float32)"] if learned_term else []),
            *(
                f"T{i} = np.empty(({block}, {spec.t_sizes[i]}), np.float32)"
                for i in range(1, t_layers + 1)
            ),
        ]
        return [
            kernels._JIT,
            f"def {name}(flat, shift, scale, {params}, x_mean, x_std, y_mean, y_std, {t_params}"
            f"s_0, {args}, stop):",
            "    n = s_0.shape[0]",
            *kernels._indent(result, 4),
            f"    if n == 0 or {empty}:",
            f"        return {returns}",
            *kernels._indent(setup, 4),
            "    n_e = w0.shape[0]",
            "    e_count = np.float32(n_e)",
            *([] if value else [f"    sel = {0 if drawn else -1}"]),
            "    div = e_count if sel < 0 else np.float32(1.0)  # the mean of all, or one member",
            *kernels._indent(work, 4),
            f"    for start in range(0, n, {block}):",
            f"        m = min({block}, n - start)",
            "        for i in range(m):",
            *(f"            S[i, {k}] = s_0[start + i, {k}]" for k in range(d)),
            *(["            V[i] = 0.0"] if value else []),
            *(["            D[i] = draws[start + i]"] if drawn else []),
            "            R[i] = start + i",
        ]

    # Eq. 4: the step's reward into the value; a terminal row leaves with it; with a floor, a row
    # also leaves (flagged) once even the best rewards from here on (bound gamma^(k+1) + .. +
    # bound gamma^(K-1) = bound tail[k + 1]) cannot lift its value above its floor (the margin covers
    # the sums' rounding), as the equations' rollout_above does
    action = "A[i]" if actor is None else "box_at(A[i])"
    reward_of = "RW[i]" if learned_reward else f"reward({st('s')}, {action}, {st('n')})"
    below = kernels.below_floor("v", "bound", "tail[k + 1]", "floor[R[i]]")
    rollout = [
        *head(
            "rollout",
            "horizon, gamma, sel, penalty, r_lo, r_hi, floor, bound, use_floor",
            [
                "out = np.zeros(n, np.float64)",
                "stopped = np.zeros(n, np.bool_)",
                *kernels.TAIL_LINES,
            ],
            "out, stopped",
            "horizon <= 0",
        ),
        "        g = 1.0",
        "        for k in range(horizon):",
        "            if stop[0] != 0:  # interrupt.run's flag, once per step of the block",
        "                return out, stopped",
        *_step_lines(d, spec, lanes, greedy, value=True),
        "            kept = 0",
        "            for i in range(m):",
        *read,
        f"                r = {reward_of}",
        *(
            ["                if penalty > 0.0:", "                    r = r - penalty * U[i]"]
            if spec.spread
            else []
        ),
        "                v = discounted_sum(V[i], g, r)",
        f"                if {ends}:",
        "                    out[R[i]] = v",
        f"                elif use_floor and {below}:",
        "                    stopped[R[i]] = True",
        "                else:",
        *(f"                    S[kept, {k}] = n{k}" for k in range(d)),
        "                    V[kept] = v",
        "                    R[kept] = R[i]",
        "                    kept += 1",
        "            m = kept",
        "            g = product(g, gamma)",
        "            if m == 0:",
        "                break",
        "        for i in range(m):",
        "            out[R[i]] = V[i]",
        "    return out, stopped",
    ]
    # the evaluator's episodes: a row that steps into a terminal state at step t has length t
    result = ["lengths = np.full(n, steps, np.int64)", "terminated = np.zeros(n, np.bool_)"]
    episodes = [
        *head("episodes", "steps", result, "lengths, terminated", "steps <= 0"),
        "        for t in range(1, steps + 1):",
        "            if stop[0] != 0:",
        "                return lengths, terminated",
        *_step_lines(d, spec, lanes, greedy, value=False),
        "            kept = 0",
        "            for i in range(m):",
        *(f"                n{k} = NS[i, {k}]" for k in range(d)),
        f"                if {ends}:",
        "                    lengths[R[i]] = t",
        "                    terminated[R[i]] = True",
        "                else:",
        *(f"                    S[kept, {k}] = n{k}" for k in range(d)),
        "                    R[kept] = R[i]",
        "                    kept += 1",
        "            m = kept",
        "            if m == 0:",
        "                break",
        "    return lengths, terminated",
    ]
    kernels_ = [rollout, episodes]
    if spec.spread:  # one step of every row on its drawn member (members_use=random_step)
        result = [
            f"s_out = np.empty((n, {d}), np.float64)",
            "r_out = np.empty(n, np.float64)",
            "t_out = np.zeros(n, np.bool_)",
        ]
        step = [
            *head("step", "draws, penalty, r_lo, r_hi", result, "s_out, r_out, t_out", "False"),
            "        for _ in range(1):  # the block's one step (the lines of a step loop's body)",
            *_step_lines(d, spec, lanes, greedy, value=True, pick="ZE[D[i], i, j]"),
            "            for i in range(m):",
            *read,
            f"                r = {reward_of}",
            "                if penalty > 0.0:",
            "                    r = r - penalty * U[i]",
            *(f"                s_out[R[i], {k}] = n{k}" for k in range(d)),
            "                r_out[R[i]] = r",
            f"                t_out[R[i]] = {ends}",
            "    return s_out, r_out, t_out",
        ]
        kernels_.append(step)
    return "\n\n\n".join("\n".join(k) for k in kernels_) + "\n"


def _step_lines(
    d: int, spec: Spec, lanes: int, greedy: list[str], value: bool, pick: str = "ZE[sel, i, j]"
) -> list[str]:
    """One step of the block's ``m`` live rows ``S[:m]`` (inside the step loop): their greedy
    actions ``A[:m]`` (``lanes`` rows per pass; a lane past the end repeats the last row), the
    members' standardised input ``X[:m]``, the members' outputs combined into ``Z[:m]`` (their
    sum, or member ``sel``'s output), the next states ``NS[:m]``; with ``value`` (a rollout), a
    learned reward ``RW[:m]`` (clipped to ``[r_lo, r_hi]``) and, spread, the disagreement
    ``U[:m]`` where ``penalty > 0``; a learned termination's logits ``T<L>[:m, 0]``."""
    sizes, out = spec.sizes, spec.sizes[-1]
    lines = [f"            for i0 in range(0, m, {lanes}):"]
    body = []
    for lane in range(lanes):
        body += [f"i{lane} = min(i0 + {lane}, m - 1)"]
        body += [f"s{lane}_{k} = S[i{lane}, {k}]" for k in range(d)]
    body += greedy
    for lane in range(lanes):
        body += [f"A[i{lane}] = a{lane}"]
    lines += kernels._indent(body, 16)
    p, n_x = spec.periodic, d + len(spec.periodic)  # the action's input column: after the state's
    lines += [
        "            for i in range(m):",
        *_feature_lines("X", "S", "x_mean", "x_std", d, p),
        f"                X[i, {n_x}] = np.float32((np.float64(A[i]) - x_mean[{n_x}]) / x_std[{n_x}])",
    ]
    if not spec.spread:  # the members' outputs summed as they come
        lines += [
            f"                for j in range({out}):",
            "                    Z[i, j] = np.float32(0.0)",
        ]
    consume = "ZE[e, i, j] = {h} + {bias}" if spec.spread else "Z[i, j] += {h} + {bias}"
    lines += ["            for e in range(n_e):"]
    lines += kernels._indent(_mlp_lines("X", "H", "w", "b", sizes, spec.m_act, "e", consume), 16)
    if spec.spread:  # the sum in the same order, or the chosen member; the disagreement
        lines += [
            "            for i in range(m):",
            f"                for j in range({out}):",
            "                    if sel < 0:",
            "                        acc = np.float32(0.0)",
            "                        for e in range(n_e):",
            "                            acc += ZE[e, i, j]",
            "                        Z[i, j] = acc",
            "                    else:",
            f"                        Z[i, j] = {pick}",
        ]
        if value:  # u = mean_j std_e(z_e,j) over the d state outputs, in float32
            lines += [
                "            if penalty > 0.0:",
                "                for i in range(m):",
                "                    usum = np.float32(0.0)",
                f"                    for j in range({d}):",
                "                        mu = np.float32(0.0)",
                "                        for e in range(n_e):",
                "                            mu += ZE[e, i, j]",
                "                        mu = mu / e_count",
                "                        var = np.float32(0.0)",
                "                        for e in range(n_e):",
                "                            dv = ZE[e, i, j] - mu",
                "                            var += dv * dv",
                "                        usum += np.float32(math.sqrt(var / e_count))",
                f"                    U[i] = np.float64(usum / np.float32({d}))",
            ]
    lines += [
        "            for i in range(m):",
        *(
            f"                NS[i, {k}] = S[i, {k}] + (np.float64(Z[i, {k}] / div) * y_std[{k}] + y_mean[{k}])"
            for k in range(d)
        ),
    ]
    for k in p:  # an angle's next state wrapped into [-pi, pi) (qmax.models.learned.angles.wrap)
        lines += [
            f"                w = NS[i, {k}] + math.pi",
            f"                NS[i, {k}] = w - 2.0 * math.pi * math.floor(w / (2.0 * math.pi)) - math.pi",
        ]
    if value and spec.reward == LEARNED:
        lines += [
            f"                r = np.float64(Z[i, {d}] / div) * y_std[{d}] + y_mean[{d}]",
            "                RW[i] = min(max(r, r_lo), r_hi)",
        ]
    if spec.termination == LEARNED:  # the classifier on the standardised next states
        lines += _feature_lines("TX", "NS", "t_mean", "t_std", d, p)
        t_last = len(spec.t_sizes) - 1
        keep = f"T{t_last}[i, j] = {{h}} + {{bias}}"
        lines += kernels._indent(
            _mlp_lines("TX", "T", "tw", "tb", spec.t_sizes, spec.t_act, "0", keep), 12
        )
    return lines


@functools.cache
def for_env(
    env: Env, q_act: int, q_n_h: int, q_head: int, identity: bool, spec: Spec,
    actor: actor_kernels.Shape | None = None,
):  # fmt: skip
    """The compiled ``rollout`` and ``episodes`` (a module) for ``env``'s state and actions, its
    known reward and termination where ``spec`` uses them (generated once per shape, cached on
    disk by numba); with ``actor``, of an actor's policy (the ``q_*`` unused; a known reward is
    the env's box twin at the interpolated action: :func:`qmax.compiled.actor.box_source`)."""
    fns = {}
    if spec.reward == KNOWN:
        fns["reward"] = env.jit_reward if actor is None else env.jit_box_reward
    if spec.termination == KNOWN:
        fns["terminal"] = env.jit_terminal
    box = (
        "" if actor is None or spec.reward != KNOWN else actor_kernels.box_source(env.action_values)
    )
    source = (
        kernels._HEADER
        + "from qmax.compiled.kernels import _discounted_sum as discounted_sum, _product as product\n"
        + f"from {__name__} import silu32 as silu\n"
        + "".join(kernels._import_line(f, alias) for alias, f in fns.items())
        + "\n\n"
        + box
        + learned_source(
            env.state_dim, env.n_actions, q_act, q_n_h, q_head, identity, spec, actor=actor
        )
    )
    deps = (__name__, *dict.fromkeys(f.py_func.__module__ for f in fns.values()))
    if actor is None:
        shape = "_".join(str(x) for x in (q_act, q_n_h, q_head, int(identity)))
    else:
        deps += (actor_kernels.__name__,)
        shape = actor.tag()
    return kernels._generated(f"learned_{env.name}_{shape}_{spec.tag()}", source, deps)


@functools.cache
def _blas_controller():
    """threadpoolctl's view of the loaded BLAS libraries (SciPy's among them), or None."""
    try:
        import scipy.linalg.cython_blas  # noqa: F401 (loads the BLAS that np.dot calls)
        import threadpoolctl
    except ImportError:
        return None
    return threadpoolctl.ThreadpoolController()


def _blas_threads():
    """SciPy's OpenBLAS starts one thread per core: the kernel's products run on one (the
    threads, if any, share out the blocks instead; OpenBLAS rounds differently on another
    thread count)."""
    controller = _blas_controller()
    if controller is None:
        return contextlib.nullcontext()
    return controller.limit(limits=1, user_api="blas")


def _member_arrays(ens) -> list[np.ndarray]:
    """``w0, b0, w1, b1, ..``: (E, in, out) and (E, out) float32, contiguous."""
    out = []
    for w, b in zip(ens.weights, ens.biases, strict=True):
        out.append(np.ascontiguousarray(w.detach().numpy(), dtype=np.float32))
        out.append(np.ascontiguousarray(b.detach().numpy()[:, 0, :], dtype=np.float32))
    return out


def _f64(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.numpy(), dtype=np.float64)


@dataclass(frozen=True)
class KernelModel:
    """What the kernels take of a learned model: its members (a :class:`qmax.models.learned.Ensemble`,
    or a slice of it), the termination classifier (``termination=learned``; else None) and
    where its reward comes from (``known`` / ``learned``)."""

    members: object
    classifier: object | None = None
    reward: str = KNOWN

    def spec(self, spread: bool) -> Spec:
        ens, cls = self.members, self.classifier
        sizes = (ens.weights[0].shape[1], *(w.shape[2] for w in ens.weights))
        if cls is None:
            return Spec(sizes, ens.activation, self.reward, spread=spread, periodic=ens.periodic)
        net = cls.net
        t_sizes = (net.weights[0].shape[1], *(w.shape[2] for w in net.weights))
        return Spec(
            sizes, ens.activation, self.reward, LEARNED, t_sizes, net.activation, spread,
            ens.periodic,
        )  # fmt: skip

    def arrays(self) -> list[np.ndarray]:
        """The kernel's arguments after the Q-network's: members, normaliser, classifier."""
        norm = self.members.norm
        out = [*_member_arrays(self.members), *map(_f64, (norm.x_mean, norm.x_std))]
        out += [_f64(norm.y_mean), _f64(norm.y_std)]
        if self.classifier is not None:
            net = self.classifier.net
            out += [*_member_arrays(net), _f64(net.norm.x_mean), _f64(net.norm.x_std)]
        return out


def _parts(n: int, threads: int) -> list[slice]:
    """``n`` rows as at most ``threads`` contiguous ranges cut at multiples of :data:`BLOCK`:
    every block, and so every row's numbers, is the same as in one call."""
    blocks = -(-n // BLOCK)
    k = max(1, min(threads, blocks))
    per = -(-blocks // k) * BLOCK
    return [slice(i, min(n, i + per)) for i in range(0, n, per)] if n else [slice(0, 0)]


def _call(kernel: str, model: KernelModel, spread: bool, env: Env, net: QNetwork, s_0, args):
    """Kernel ``kernel`` of ``for_env`` for ``net`` and ``model`` on the states ``s_0`` (N, d);
    ``args(rows)`` gives its trailing arguments for a range of rows. With torch's ``threads`` > 1
    the rows go in that many ranges of whole blocks to as many threads (the kernels release the
    GIL), each product on one BLAS thread: the same numbers on any thread count. Every range
    runs on a worker thread of :func:`qmax.compiled.interrupt.run` (a signal stops them all)."""
    if isinstance(net, Actor):  # its index acts (qmax.compiled.actor.policy_lines)
        if not actor_kernels.supported_shape(net):
            raise ValueError("a learned model's kernels take an actor of one hidden layer")
        module = for_env(env, 0, 0, 0, True, model.spec(spread), actor=actor_kernels.shape(net))
        lead = (*actor_kernels.inputs(net), *model.arrays())
    else:
        _, _, q_act, q_n_h, q_head = kernels._shape(net)
        module = for_env(env, q_act, q_n_h, q_head, net.normalizer is None, model.spec(spread))
        lead = (net.flat.numpy(), *kernels._input_map(net), *model.arrays())
    fn = getattr(module, kernel)
    s = np.ascontiguousarray(s_0.numpy(), dtype=np.float64)
    parts = _parts(s.shape[0], torch.get_num_threads())
    calls = [functools.partial(_part, fn, lead, s[rows], args(rows)) for rows in parts]
    with _blas_threads():
        done = interrupt.run(calls)
    if len(done) == 1:
        return done[0]
    return tuple(np.concatenate(piece) for piece in zip(*done, strict=True))


def _part(fn, lead: tuple, s: np.ndarray, tail: tuple, stop: np.ndarray):
    return fn(*lead, s, *tail, stop)


NO_CLIP = 1e300  # r_lo, r_hi without a reward range (fast-math: the kernel's numbers stay finite)


def rollout_values(
    model: KernelModel,
    env: Env,
    net: QNetwork,
    s_0: torch.Tensor,
    horizon: int,
    gamma: float,
    *,
    member: int | None = None,
    penalty: float = 0.0,
    reward_range: tuple[float, float] | None = None,
    floor: torch.Tensor | None = None,
    reward_max: float | None = None,
) -> torch.Tensor:
    """``V_MB^{greedy(net)}(s_0)``: (N, d) -> (N,) float64 (the module docstring), stepping the
    members' mean, or member ``member``'s output (``penalty > 0`` needs every member: the
    disagreement ``u``); a learned reward clipped to ``reward_range``; every reward less
    ``penalty * u``. With ``floor`` (N,) and ``reward_max`` (a bound of every reward), a row
    whose value cannot exceed its floor gives ``-inf`` as soon as that is certain (max mode's
    running max ``max(floor, v)`` is the same)."""
    spread = penalty > 0
    if member is not None and not spread:  # one member alone: its slice, the mean of one
        model = KernelModel(model.members.member(member), model.classifier, model.reward)
        member = None
    r_lo, r_hi = reward_range if reward_range is not None else (-NO_CLIP, NO_CLIP)
    use_floor = floor is not None and reward_max is not None
    low = np.zeros(s_0.shape[0], np.float64)
    if use_floor:
        low = np.nan_to_num(floor.numpy().astype(np.float64), nan=-kernels.FLOOR_CAP).clip(
            -kernels.FLOOR_CAP, kernels.FLOOR_CAP
        )
    # the rest of a row's value is at most reward_max per step where that is positive; where it
    # is not, termination may end the sum at once: at most 0
    bound = max(reward_max, 0.0) if use_floor else 0.0
    sel = -1 if member is None else int(member)

    def args(rows: slice) -> tuple:
        return (horizon, gamma, sel, float(penalty), float(r_lo), float(r_hi), low[rows], bound,
                use_floor)  # fmt: skip

    out, stopped = _call("rollout", model, spread, env, net, s_0, args)
    out[stopped] = -np.inf
    return torch.from_numpy(out)


def step(
    model: KernelModel,
    env: Env,
    net: QNetwork,
    s_t: torch.Tensor,
    draws: torch.Tensor,
    *,
    penalty: float = 0.0,
    reward_range: tuple[float, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of ``greedy(net)`` from each row of ``s_t`` (N, d) on its member ``draws[row]``
    (``members_use=random_step``), as :class:`qmax.models.learned.StepModel` takes it: the next states
    (N, d), the rewards (N,) (a learned one clipped to ``reward_range``; less ``penalty * u``)
    and the terminations (N,) bool."""
    r_lo, r_hi = reward_range if reward_range is not None else (-NO_CLIP, NO_CLIP)
    d = np.ascontiguousarray(draws.numpy(), dtype=np.int64)

    def args(rows: slice) -> tuple:
        return d[rows], float(penalty), float(r_lo), float(r_hi)

    s_tp1, r_t, terminal_t = _call("step", model, True, env, net, s_t, args)
    return torch.from_numpy(s_tp1), torch.from_numpy(r_t), torch.from_numpy(terminal_t)


def episode_lengths(
    model: KernelModel, env: Env, net: QNetwork, starts: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The episodes of ``greedy(net)`` on the members' mean from ``starts`` (E, d), up to
    ``steps`` steps: each one's length, the terminal step included (``steps`` if it never
    terminated), and whether it terminated, (E,) int64 and (E,) bool, as
    :func:`qmax.method.evaluate.episode_lengths` on the mean (the module docstring)."""
    lengths, terminated = _call("episodes", model, False, env, net, starts, lambda rows: (steps,))
    return torch.from_numpy(lengths), torch.from_numpy(terminated)
