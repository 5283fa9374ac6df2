"""The compiled (numba) rollouts and episodes of a learned ensemble in its default use.

Covered: ``dynamics=learned`` with ``members_use=mean``, ``pessimism=none``, the environment's
known reward and termination (``reward=known``, ``termination=known``, an env with equations),
under the greedy policy of a one-hidden-layer Q-network (either head, with or without an input
normaliser). :attr:`qmax.learned.LearnedModel.kernels` (and ``episode_kernels``, the same)
says when; :mod:`qmax.backends` then calls :meth:`qmax.learned.LearnedModel.compiled_rollouts`
and :meth:`~qmax.learned.LearnedModel.compiled_episodes` (the episodes of ``model_survival``),
which call :func:`rollout_values` and :func:`episode_lengths` here. Everything else of the
learned model (the random member uses, pessimism, a learned reward or termination classifier)
stays on the torch path.

``rollout(flat, shift, scale, w0, b0, .., x_mean, x_std, y_mean, y_std, s_0, horizon, gamma)``
computes Eq. 4 exactly as :meth:`qmax.learned.LearnedModel.rollout_values` does with
``select="mean"``, ``penalty=0``:

    ``a_k = argmax_a Q(s_k, a)`` (:func:`qmax.kernels.greedy_lines`, ties to the lowest action),
    ``z_x = float32(([s_k, a_k] - mu_x) / sigma_x)``,
    ``z = (1/E) sum_e member_e(z_x)`` (float32; each member ``h <- act(h W_l + b_l)``, no
    activation on the last layer),
    ``s_{k+1} = s_k + (float64(z) sigma_y + mu_y)``,
    ``V += gamma^k R(s_k, a_k, s_{k+1})`` (the env's ``jit_reward``), stop after a
    ``jit_terminal(s_{k+1})`` (the reward into it counts).

``episodes(flat, shift, scale, w0, b0, .., x_mean, x_std, y_mean, y_std, s_0, steps)`` takes
the same steps (the same lines: the greedy actions, the mean's next state; no reward) from each
start state for up to ``steps`` steps and returns ``lengths`` (int64: the step ``t`` at which
``jit_terminal(s_t)``, the terminal step included; ``steps`` if none) and ``terminated``
(bool), as :func:`qmax.evaluate.episode_lengths` on the ensemble mean does. Over thousands of
steps an episode may part from torch's by rounding (a near-tie action, a state at a bound).

Rows go through in blocks of :data:`BLOCK`: all live rows of a block take one step together, so
each member layer is one matrix product (``np.dot``: BLAS ``sgemm``) over the block's live rows;
a row that terminates leaves the block (the live rows are compacted, in order). The float32
products are BLAS's, so the values agree with torch's to rounding (another summation order),
not bit for bit. The kernel is generated per shape (Q-network, member layers and activation)
and cached on disk like :mod:`qmax.kernels`' (:func:`qmax.kernels._generated`).

The products run on SciPy's BLAS with torch's thread count (``threads``; :func:`_blas_threads`):
OpenBLAS rounds differently on another thread count, so the same config gives the same numbers,
another ``threads`` another rounding. A row's value may also move to rounding with the rows that
share its block (BLAS blocks a short matrix differently), as torch's batched products do.

SiLU is ``z / (1 + exp(-z))`` in float32 (torch's formula) with a vectorisable ``exp``
(:func:`exp32`; ``math.exp`` is a scalar libm call here: no SVML), about 1 ulp from torch's.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util

import numpy as np
import torch
from numba import njit, types
from numba.extending import intrinsic

from qmax import kernels
from qmax.envs import Env
from qmax.networks import QNetwork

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


def learned_source(
    d: int,
    n_a: int,
    q_act: int,
    q_n_h: int,
    q_head: int,
    identity: bool,
    sizes: tuple[int, ...],
    m_act: str,
    block: int = BLOCK,
    lanes: int = LANES,
) -> str:
    """The source of ``rollout`` and ``episodes`` (module docstring) for a Q-network of shape
    ``(d, n_a, q_act, q_n_h, q_head)`` (``identity``: no input normaliser;
    :func:`qmax.kernels.greedy_lines`) and members of layer sizes ``sizes`` = ``(d + 1, h_1, ..,
    out)`` with activation ``m_act``; it calls the names ``reward``, ``terminal`` (the env's
    twins), ``discounted_sum``, ``product``. Both kernels take one step of a block's live rows by
    the same lines (:func:`_step_lines`): the greedy actions and the ensemble mean's output."""
    layers = len(sizes) - 1
    setup, greedy = kernels.greedy_lines(d, n_a, q_act, q_n_h, q_head, lanes, identity)
    params = ", ".join(f"w{i}, b{i}" for i in range(layers))
    st = lambda p: ", ".join(f"{p}{k}" for k in range(d))  # noqa: E731
    step = _step_lines(d, sizes, m_act, lanes, greedy)
    next_state = [
        *(f"                s{k} = S[i, {k}]" for k in range(d)),
        *(
            f"                n{k} = s{k} + (np.float64(Z[i, {k}] / e_count) * y_std[{k}] + y_mean[{k}])"
            for k in range(d)
        ),
    ]

    def head(name: str, args: str, result: list[str], returns: str, empty: str) -> list[str]:
        """The kernel's start: its result, the work arrays, a block's live rows ``S``, ``R``
        (their rows of ``s_0``) and (``rollout``) their values ``V``."""
        value = name == "rollout"
        return [
            kernels._JIT,
            f"def {name}(flat, shift, scale, {params}, x_mean, x_std, y_mean, y_std, s_0, {args}):",
            "    n = s_0.shape[0]",
            *kernels._indent(result, 4),
            f"    if n == 0 or {empty}:",
            f"        return {returns}",
            *kernels._indent(setup, 4),
            "    n_e = w0.shape[0]",
            "    e_count = np.float32(n_e)",
            f"    S = np.empty(({block}, {d}), np.float64)",
            *([f"    V = np.empty({block}, np.float64)"] if value else []),
            f"    R = np.empty({block}, np.int64)",
            f"    A = np.empty({block}, np.int64)",
            f"    X = np.empty(({block}, {sizes[0]}), np.float32)",
            *(
                f"    H{i} = np.empty(({block}, {sizes[i]}), np.float32)"
                for i in range(1, layers + 1)
            ),
            f"    Z = np.empty(({block}, {sizes[-1]}), np.float32)",
            f"    for start in range(0, n, {block}):",
            f"        m = min({block}, n - start)",
            "        for i in range(m):",
            *(f"            S[i, {k}] = s_0[start + i, {k}]" for k in range(d)),
            *(["            V[i] = 0.0"] if value else []),
            "            R[i] = start + i",
        ]

    # Eq. 4: the step's reward into the value; a terminal row leaves with it
    rollout = [
        *head(
            "rollout", "horizon, gamma", ["out = np.zeros(n, np.float64)"], "out", "horizon <= 0"
        ),
        "        g = 1.0",
        "        for _k in range(horizon):",
        *step,
        "            kept = 0",
        "            for i in range(m):",
        *next_state,
        f"                v = discounted_sum(V[i], g, reward({st('s')}, A[i], {st('n')}))",
        f"                if terminal({st('n')}):",
        "                    out[R[i]] = v",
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
        "    return out",
    ]
    # the evaluator's episodes: a row that steps into a terminal state at step t has length t
    result = ["lengths = np.full(n, steps, np.int64)", "terminated = np.zeros(n, np.bool_)"]
    episodes = [
        *head("episodes", "steps", result, "lengths, terminated", "steps <= 0"),
        "        for t in range(1, steps + 1):",
        *step,
        "            kept = 0",
        "            for i in range(m):",
        *next_state,
        f"                if terminal({st('n')}):",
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
    return "\n".join(rollout) + "\n\n\n" + "\n".join(episodes) + "\n"


def _step_lines(
    d: int, sizes: tuple[int, ...], m_act: str, lanes: int, greedy: list[str]
) -> list[str]:
    """One step of the block's ``m`` live rows ``S[:m]`` (inside the step loop): their greedy
    actions ``A[:m]`` (``lanes`` rows per pass; a lane past the end repeats the last row), the
    members' standardised input ``X[:m]`` and the sum of the members' outputs ``Z[:m]``."""
    layers = len(sizes) - 1
    lines = [f"            for i0 in range(0, m, {lanes}):"]
    body = []
    for lane in range(lanes):
        body += [f"i{lane} = min(i0 + {lane}, m - 1)"]
        body += [f"s{lane}_{k} = S[i{lane}, {k}]" for k in range(d)]
    body += greedy
    for lane in range(lanes):
        body += [f"A[i{lane}] = a{lane}"]
    lines += kernels._indent(body, 16)
    lines += [
        "            for i in range(m):",
        *(
            f"                X[i, {k}] = np.float32((S[i, {k}] - x_mean[{k}]) / x_std[{k}])"
            for k in range(d)
        ),
        f"                X[i, {d}] = np.float32((np.float64(A[i]) - x_mean[{d}]) / x_std[{d}])",
        f"                for j in range({sizes[-1]}):",
        "                    Z[i, j] = np.float32(0.0)",
        "            for e in range(n_e):",
    ]
    prev = "X"
    for layer in range(layers):
        cur = f"H{layer + 1}"
        lines += [f"                np.dot({prev}[:m], w{layer}[e], {cur}[:m])"]
        lines += [
            "                for i in range(m):",
            f"                    for j in range({sizes[layer + 1]}):",
        ]
        if layer < layers - 1:
            lines += [
                f"                        v = {cur}[i, j] + b{layer}[e, j]",
                f"                        {cur}[i, j] = {_member_activation(m_act, 'v')}",
            ]
        else:
            lines += [f"                        Z[i, j] += {cur}[i, j] + b{layer}[e, j]"]
        prev = cur
    return lines


@functools.cache
def for_env(
    env: Env,
    q_act: int,
    q_n_h: int,
    q_head: int,
    identity: bool,
    sizes: tuple[int, ...],
    m_act: str,
):
    """The compiled ``rollout`` and ``episodes`` (a module) for ``env``'s known reward and
    termination (generated once per shape, cached on disk by numba)."""
    fns = {"reward": env.jit_reward, "terminal": env.jit_terminal}
    source = (
        kernels._HEADER
        + "from qmax.kernels import _discounted_sum as discounted_sum, _product as product\n"
        + f"from {__name__} import silu32 as silu\n"
        + "".join(kernels._import_line(f, alias) for alias, f in fns.items())
        + "\n\n"
        + learned_source(env.state_dim, env.n_actions, q_act, q_n_h, q_head, identity, sizes, m_act)
    )
    deps = (__name__, *dict.fromkeys(f.py_func.__module__ for f in fns.values()))
    shape = "_".join(str(x) for x in (q_act, q_n_h, q_head, int(identity), *sizes))
    return kernels._generated(f"learned_{env.name}_{m_act}_{shape}", source, deps)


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
    """SciPy's OpenBLAS starts one thread per core: the kernel's products run on as many
    threads as torch's (``threads``, one in the benchmarks), not on every core."""
    controller = _blas_controller()
    if controller is None:
        return contextlib.nullcontext()
    return controller.limit(limits=torch.get_num_threads(), user_api="blas")


def _member_arrays(ens) -> list[np.ndarray]:
    """``w0, b0, w1, b1, ..``: (E, in, out) and (E, out) float32, contiguous."""
    out = []
    for w, b in zip(ens.weights, ens.biases, strict=True):
        out.append(np.ascontiguousarray(w.detach().numpy(), dtype=np.float32))
        out.append(np.ascontiguousarray(b.detach().numpy()[:, 0, :], dtype=np.float32))
    return out


def _call(kernel: str, ens, env: Env, net: QNetwork, s_0: torch.Tensor, *args):
    """Kernel ``kernel`` of ``for_env`` for ``net`` and ``ens`` on the states ``s_0`` (N, d) and
    its trailing ``args``, on torch's BLAS thread count."""
    _, _, q_act, q_n_h, q_head = kernels._shape(net)
    sizes = (ens.weights[0].shape[1], *(w.shape[2] for w in ens.weights))
    module = for_env(env, q_act, q_n_h, q_head, net.normalizer is None, sizes, ens.activation)
    norm = ens.norm
    f64 = lambda t: np.ascontiguousarray(t.numpy(), dtype=np.float64)  # noqa: E731
    s = np.ascontiguousarray(s_0.numpy(), dtype=np.float64)
    with _blas_threads():
        return getattr(module, kernel)(
            net.flat.numpy(), *kernels._input_map(net), *_member_arrays(ens),
            f64(norm.x_mean), f64(norm.x_std), f64(norm.y_mean), f64(norm.y_std), s, *args,
        )  # fmt: skip


def rollout_values(
    ens, env: Env, net: QNetwork, s_0: torch.Tensor, horizon: int, gamma: float
) -> torch.Tensor:
    """``V_MB^{greedy(net)}(s_0)`` on the ensemble mean ``ens`` with ``env``'s known reward and
    termination: (N, d) -> (N,) float64 (the module docstring)."""
    return torch.from_numpy(_call("rollout", ens, env, net, s_0, horizon, gamma))


def episode_lengths(
    ens, env: Env, net: QNetwork, starts: torch.Tensor, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The episodes of ``greedy(net)`` on the ensemble mean ``ens`` with ``env``'s known
    termination from ``starts`` (E, d), up to ``steps`` steps: each one's length, the terminal
    step included (``steps`` if it never terminated), and whether it terminated, (E,) int64 and
    (E,) bool, as :func:`qmax.evaluate.episode_lengths` on the mean (the module docstring)."""
    lengths, terminated = _call("episodes", ens, env, net, starts, steps)
    return torch.from_numpy(lengths), torch.from_numpy(terminated)
