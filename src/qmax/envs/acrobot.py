"""Acrobot (Gymnasium ``Acrobot-v1``): batched dynamics, Gymnasium's reward, termination.

All torch functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 4)`` ordered ``(theta1, theta2, dtheta1, dtheta2)`` (Gymnasium's internal
``env.unwrapped.state``, not its 6-d ``cos/sin`` observation); ``theta1`` is the angle of the
first link from hanging straight down, ``theta2`` the angle of the second link relative to the
first. Actions are integer tensors ``(...)``: 0, 1, 2 apply the torque -1, 0, +1 to the joint
between the links. The ``*_nb`` functions are the compiled twins used by :mod:`qmax.compiled.kernels`
(the same expressions, one state at a time).

The dynamics are Gymnasium's default ``book_or_nips = "book"`` equations (Sutton & Barto), one
classical RK4 step over ``dt = 0.2`` (Gymnasium's ``rk4`` with ``t = [0, dt]``), then the angles
are wrapped into ``[-pi, pi]`` by Gymnasium's ``wrap`` loop and the velocities clipped to
``+-4 pi`` and ``+-9 pi`` by its ``bound``. Gymnasium integrates the state augmented with the
torque, whose derivative is 0; ``a + dt/2 * 0.0 == a`` exactly, so here the torque is simply
carried along. Expressions are written in Gymnasium's order so that the results agree to the
last bit where the elementary functions do. Gymnasium computes on NumPy float64 scalars, whose
``cos/sin`` and ``x**2`` are the C library's ``cos/sin`` and ``pow(x, 2.0)``; the numba twins
call the same functions (:func:`_pow` keeps ``pow``, which is not always ``x * x``) and agree
with Gymnasium bit for bit; the torch functions square by ``x * x`` and use torch's vectorised
``cos/sin``, which differ from the C library's by an ulp now and then (after one step the states
differ by up to ~1e-13, in about 1 of 150 states).

Gymnasium stores its reset state as float32 (``uniform(-0.1, 0.1, 4).astype(float32)``) but
steps in float64 (``np.append`` of the float torque promotes, and ``rk4`` writes into a float64
array), so every state after the first step is float64; :func:`reset_states` reproduces the
float32 rounding of the start state.
"""

from __future__ import annotations

import math

import torch
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from qmax.envs.base import Env, Probe, set_state_of, state_of

PI = math.pi  # numpy.pi, which Gymnasium uses, is the same double
DT = 0.2  # integration time step [s]
LINK_LENGTH_1 = 1.0  # l1 [m]
LINK_LENGTH_2 = 1.0  # [m] (enters only the rendering)
LINK_MASS_1 = 1.0  # m1 [kg]
LINK_MASS_2 = 1.0  # m2 [kg]
LINK_COM_POS_1 = 0.5  # lc1 [m], position of the centre of mass of link 1
LINK_COM_POS_2 = 0.5  # lc2 [m]
LINK_MOI = 1.0  # I1 = I2, moments of inertia of both links
GRAVITY = 9.8  # g
MAX_VEL_1 = 4 * PI
MAX_VEL_2 = 9 * PI
AVAIL_TORQUE = (-1.0, 0.0, 1.0)  # torque of actions 0, 1, 2
RESET_LOW = -0.1  # Acrobot-v1 reset: uniform(-0.1, 0.1) per state variable, as float32
RESET_HIGH = 0.1

REWARD_DEFINITION = "r = 0 if s_tp1 is terminal (-cos th1 - cos(th2 + th1) > 1) else -1 (Gymnasium)"

# Gymnasium's local names in `_dsdt`
m1, m2, l1 = LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1
lc1, lc2 = LINK_COM_POS_1, LINK_COM_POS_2
I1 = I2 = LINK_MOI
g = GRAVITY


def _dsdt(theta1, theta2, dtheta1, dtheta2, a):
    """The book equations of motion: ``(dtheta1, dtheta2, ddtheta1, ddtheta2)``.

    ``d1 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos th2) + I1 + I2``;
    ``d2 = m2 (lc2^2 + l1 lc2 cos th2) + I2``;
    ``phi2 = m2 lc2 g cos(th1 + th2 - pi/2)``;
    ``phi1 = -m2 l1 lc2 dth2^2 sin th2 - 2 m2 l1 lc2 dth2 dth1 sin th2
    + (m1 lc1 + m2 l1) g cos(th1 - pi/2) + phi2``;
    ``ddth2 = (a + d2/d1 phi1 - m2 l1 lc2 dth1^2 sin th2 - phi2) / (m2 lc2^2 + I2 - d2^2/d1)``;
    ``ddth1 = -(d2 ddth2 + phi1) / d1``.

    Elementwise on tensors; :func:`_dsdt_nb` is its twin on floats.
    """
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * torch.cos(theta2)) + I1 + I2
    d2 = m2 * (lc2**2 + l1 * lc2 * torch.cos(theta2)) + I2
    phi2 = m2 * lc2 * g * torch.cos(theta1 + theta2 - PI / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * torch.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * torch.sin(theta2)
        + (m1 * lc1 + m2 * l1) * g * torch.cos(theta1 - PI / 2)
        + phi2
    )
    ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * torch.sin(theta2) - phi2) / (
        m2 * lc2**2 + I2 - d2**2 / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return dtheta1, dtheta2, ddtheta1, ddtheta2


def _wrap(x: torch.Tensor, m: float, M: float) -> torch.Tensor:
    """Gymnasium's ``wrap``: subtract ``M - m`` while ``x > M``, then add it while ``x < m``.

    Repeated subtraction, not a remainder, so the rounding is Gymnasium's (an infinite ``x``
    would loop forever here as there).
    """
    diff = M - m
    while bool((x > M).any()):
        x = torch.where(x > M, x - diff, x)
    while bool((x < m).any()):
        x = torch.where(x < m, x + diff, x)
    return x


def step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """One step of ``Acrobot-v1``: RK4 of :func:`_dsdt` over ``dt``, wrap, bound.

    ``k1 = f(y0)``, ``k2 = f(y0 + dt/2 k1)``, ``k3 = f(y0 + dt/2 k2)``, ``k4 = f(y0 + dt k3)``,
    ``y1 = y0 + dt/6 (k1 + 2 k2 + 2 k3 + k4)``; then ``theta1, theta2`` wrapped into
    ``[-pi, pi]``, ``dtheta1`` clipped to ``+-4 pi``, ``dtheta2`` to ``+-9 pi``.

    s_t: (..., 4) float64; a_t: (...) integer in {0, 1, 2}. Returns s_tp1: (..., 4).
    """
    torque = torch.tensor(AVAIL_TORQUE, dtype=s_t.dtype, device=s_t.device)[a_t.long()]
    dt = DT
    dt2 = dt / 2.0
    y0 = s_t.unbind(-1)
    k1 = _dsdt(*y0, torque)
    k2 = _dsdt(*(y + dt2 * k for y, k in zip(y0, k1, strict=True)), torque)
    k3 = _dsdt(*(y + dt2 * k for y, k in zip(y0, k2, strict=True)), torque)
    k4 = _dsdt(*(y + dt * k for y, k in zip(y0, k3, strict=True)), torque)
    theta1, theta2, dtheta1, dtheta2 = (
        y + dt / 6.0 * (c1 + 2 * c2 + 2 * c3 + c4)
        for y, c1, c2, c3, c4 in zip(y0, k1, k2, k3, k4, strict=True)
    )
    return torch.stack(
        (
            _wrap(theta1, -PI, PI),
            _wrap(theta2, -PI, PI),
            dtheta1.clamp(-MAX_VEL_1, MAX_VEL_1),
            dtheta2.clamp(-MAX_VEL_2, MAX_VEL_2),
        ),
        dim=-1,
    )


def terminal(s: torch.Tensor) -> torch.Tensor:
    """The goal of ``Acrobot-v1``: the free end above the bar, ``-cos th1 - cos(th2 + th1) > 1``.

    (..., 4) -> (...) bool.
    """
    return -torch.cos(s[..., 0]) - torch.cos(s[..., 1] + s[..., 0]) > 1.0


def reward(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
    """Gymnasium's reward: 0 into a terminal (goal) state, -1 otherwise. Returns (...)."""
    return torch.where(terminal(s_tp1), 0.0, -1.0).to(s_tp1.dtype)


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states of Acrobot-v1: uniform(-0.1, 0.1)^4 rounded to float32. (n, 4) float64.

    The rounding can put a value at ``float32(0.1) = 0.10000000149...``, just beyond 0.1, as in
    Gymnasium.
    """
    u = torch.rand((n, 4), generator=generator, dtype=torch.float64)
    s = RESET_LOW + (RESET_HIGH - RESET_LOW) * u  # numpy's uniform: low + (high - low) * u
    return s.to(torch.float32).to(torch.float64)


# -- compiled twins (numba): one state as 4 floats, the next state returned as a tuple -----------
@intrinsic
def _pow(typingctx, x, y):
    """The C library's ``pow(x, y)`` on float64, as Python's and NumPy's scalar ``x**2``.

    Gymnasium squares NumPy float64 scalars with ``**``, which calls ``pow``; glibc's ``pow`` is
    not correctly rounded (its error is up to 0.52 ulp), so ``pow(x, 2.0)`` differs from
    ``x * x`` in the last bit for about 1 in 1000 ``x``. numba and LLVM would turn ``x**2`` and
    ``math.pow(x, 2.0)`` into ``x * x``; a call to a ``pow`` declared ``nobuiltin`` is kept.
    """
    sig = types.float64(types.float64, types.float64)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.DoubleType(), [ir.DoubleType(), ir.DoubleType()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "pow")
        fn.attributes.add("nobuiltin")
        return builder.call(fn, args)

    return sig, codegen


@njit(cache=True, nogil=True, fastmath=False)
def _dsdt_nb(theta1, theta2, dtheta1, dtheta2, a):
    """:func:`_dsdt` on floats: the same expressions, squares of variables by the C ``pow``."""
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * math.cos(theta2)) + I1 + I2
    d2 = m2 * (lc2**2 + l1 * lc2 * math.cos(theta2)) + I2
    phi2 = m2 * lc2 * g * math.cos(theta1 + theta2 - PI / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * _pow(dtheta2, 2.0) * math.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * math.sin(theta2)
        + (m1 * lc1 + m2 * l1) * g * math.cos(theta1 - PI / 2)
        + phi2
    )
    ddtheta2 = (
        a + d2 / d1 * phi1 - m2 * l1 * lc2 * _pow(dtheta1, 2.0) * math.sin(theta2) - phi2
    ) / (m2 * lc2**2 + I2 - _pow(d2, 2.0) / d1)
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return dtheta1, dtheta2, ddtheta1, ddtheta2


@njit(cache=True, nogil=True, fastmath=False)
def _wrap_nb(x, m, M):
    """Gymnasium's ``wrap`` on a float."""
    diff = M - m
    while x > M:
        x = x - diff
    while x < m:
        x = x + diff
    return x


@njit(cache=True, nogil=True, fastmath=False)
def step_nb(y0, y1, y2, y3, a):
    """:func:`step` for one state ``(theta1, theta2, dtheta1, dtheta2)``: the next one."""
    if a == 0:
        torque = AVAIL_TORQUE[0]
    elif a == 1:
        torque = AVAIL_TORQUE[1]
    else:
        torque = AVAIL_TORQUE[2]
    dt = DT
    dt2 = dt / 2.0
    a0, a1, a2, a3 = _dsdt_nb(y0, y1, y2, y3, torque)
    b0, b1, b2, b3 = _dsdt_nb(y0 + dt2 * a0, y1 + dt2 * a1, y2 + dt2 * a2, y3 + dt2 * a3, torque)
    c0, c1, c2, c3 = _dsdt_nb(y0 + dt2 * b0, y1 + dt2 * b1, y2 + dt2 * b2, y3 + dt2 * b3, torque)
    d0, d1, d2, d3 = _dsdt_nb(y0 + dt * c0, y1 + dt * c1, y2 + dt * c2, y3 + dt * c3, torque)
    n0 = y0 + dt / 6.0 * (a0 + 2 * b0 + 2 * c0 + d0)
    n1 = y1 + dt / 6.0 * (a1 + 2 * b1 + 2 * c1 + d1)
    n2 = y2 + dt / 6.0 * (a2 + 2 * b2 + 2 * c2 + d2)
    n3 = y3 + dt / 6.0 * (a3 + 2 * b3 + 2 * c3 + d3)
    return (
        _wrap_nb(n0, -PI, PI),
        _wrap_nb(n1, -PI, PI),
        min(max(n2, -MAX_VEL_1), MAX_VEL_1),  # Gymnasium's `bound`
        min(max(n3, -MAX_VEL_2), MAX_VEL_2),
    )


@njit(cache=True, nogil=True, fastmath=False)
def terminal_nb(theta1, theta2, dtheta1, dtheta2):
    """:func:`terminal` of one state."""
    return -math.cos(theta1) - math.cos(theta2 + theta1) > 1.0


@njit(cache=True, nogil=True, fastmath=False)
def reward_nb(theta1, theta2, dtheta1, dtheta2, a, theta1_n, theta2_n, dtheta1_n, dtheta2_n):
    """:func:`reward` of one transition (it depends on the next state only)."""
    return 0.0 if terminal_nb(theta1_n, theta2_n, dtheta1_n, dtheta2_n) else -1.0


ENV = Env(
    name="acrobot",
    gym_id="Acrobot-v1",
    state_names=("theta1", "theta2", "dtheta1", "dtheta2"),
    action_names=("torque -1", "torque 0", "torque +1"),
    success="goal",
    reward_definition=REWARD_DEFINITION,
    step=step,
    reward=reward,
    terminal=terminal,
    reset_states=reset_states,
    probe=Probe(
        variable=0, low=-PI, high=PI, fixed=(0.0, 0.0, 0.0, 0.0), label="link-1 angle theta1 (rad)"
    ),
    get_state=state_of,
    set_state=set_state_of,
    jit_step=step_nb,
    jit_reward=reward_nb,
    jit_terminal=terminal_nb,
    reward_max=0.0,  # -1 per step, 0 on the step that reaches the goal
    periodic=(0, 1),  # theta1, theta2: wrapped into [-pi, pi] by every step
    observation="acrobot",  # Gymnasium's [cos t1, sin t1, cos t2, sin t2, dt1, dt2] -> the state
)
