"""Continuous mountain car (Gymnasium ``MountainCarContinuous-v0``): batched dynamics, Gymnasium's
reward and termination, an energy-pumping controller.

All torch functions are pure and batched over leading dimensions; states are float64 tensors
``(..., 2)`` ordered ``(position, velocity)``; actions are float tensors ``(...)``: the force, a
box action in ``[-1, 1]``. The ``*_nb`` functions are the compiled twins (the same expressions, one
state at a time).

Dynamics and reward (``power = 0.0015``)::

    force     = min(max(a, -1), 1)
    velocity' = clip(velocity + force power - 0.0025 cos(3 position), -0.07, 0.07)
    position' = clip(position + velocity', -1.2, 0.6);  velocity' = 0 at the left wall moving left
    terminal  = position' >= 0.45 and velocity' >= 0
    r         = 100 [terminal] - 0.1 a^2

The reward charges the action as given, before clipping (Gymnasium's ``math.pow(action[0], 2)``),
so it is at most 100 (the goal step with no force); success is the goal within 999 steps, the
episode's time limit (:func:`success`; Gymnasium's ``reward_threshold`` is 90, a return).

Precision. Gymnasium's state is float64 only between a reset and the first step (its reset stores
``np.array([uniform(-0.6, -0.4), 0])``); every step stores ``np.array([position, velocity],
dtype=np.float32)``. Under NumPy 2's promotion rules (NEP 50: a NumPy float32 with a Python float
or int stays float32, the Python number first cast to float32, comparisons included) the step
mixes precisions:

* the action is float32 (the action space's dtype; here an action is first rounded to float32);
  ``min(max(a, -1.0), 1.0)`` keeps the float32 scalar inside ``[-1, 1]`` and returns the Python
  float bound outside it;
* ``force * power`` is then ``float32(a float32(0.0015))`` inside, the float64 ``+-0.0015``
  outside; ``3 * position`` is ``float32(3 position)`` for a float32 state; ``math.cos`` and
  ``0.0025 * cos`` are float64; ``force * power - 0.0025 cos`` is ``float32(p - float32(g))`` for
  a float32 force, float64 otherwise;
* ``velocity += ...`` is ``float32(v + float32(acc))`` for a float32 state (float64 for the reset
  state); the clips and the wall compare float32 values with ``float32(0.07)``, ``float32(0.6)``,
  ``float32(-1.2)``, and the goal test ``position >= 0.45`` compares with ``float32(0.45)`` =
  0.449999988. The next state is rounded to float32.

Here a state both of whose values are float32 values is Gymnasium's float32 state (every state
after a step) and any other is its float64 reset state; :func:`set_state` writes them into
Gymnasium with the same dtype, so both sides take the same path. Each float32 operation is the
float64 one rounded through float32 (``.to(torch.float32)``; exact for one ``+``, ``-`` or ``*`` of
float32 values, 53 >= 2 * 24 + 2 bits). The step then agrees with Gymnasium's bit for bit (the
cosine's last bit, where torch's vectorised cosine differs from the C library's, is rounded away by
the float32 results). :func:`terminal` sees only the stored float32 state: exact after a float32
step; after a step from a float64 state Gymnasium tests the unrounded position against 0.45, and
a position within ~1.5e-8 of 0.45 can round across it (no reset state is within one step of the
goal). The car's reset state whose position happens to be a float32 value (a chance of ~2^-29)
would be stepped here as a float32 state.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit

from qmax.envs import grid
from qmax.envs.base import Env, Probe, state_of

MIN_ACTION = -1.0
MAX_ACTION = 1.0
MIN_POSITION = -1.2
MAX_POSITION = 0.6
MAX_SPEED = 0.07
GOAL_POSITION = 0.45
GOAL_VELOCITY = 0.0  # the default goal_velocity=0 (a Python int)
POWER = 0.0015
GRAVITY = 0.0025
GOAL_REWARD = 100.0
ACTION_COST = 0.1
RESET_LOW = -0.6  # reset: position uniform(-0.6, -0.4), velocity 0
RESET_HIGH = -0.4
EPISODE_STEPS = 999  # Gymnasium's time limit
REWARD_THRESHOLD = 90.0  # Gymnasium's reward_threshold (a return; not our success)


def _as_f32(x: float) -> float:
    return float(np.float32(x))


# the Python constants as a float32 operand meets them (NEP 50: cast to float32)
POWER_F32 = _as_f32(POWER)
MAX_SPEED_F32 = _as_f32(MAX_SPEED)  # 0.07000000029
MIN_POSITION_F32 = _as_f32(MIN_POSITION)  # -1.2000000477
MAX_POSITION_F32 = _as_f32(MAX_POSITION)  # 0.6000000238
GOAL_POSITION_F32 = _as_f32(GOAL_POSITION)  # 0.4499999881

REWARD_DEFINITION = "r = 100 on the step into the goal, minus 0.1 a^2 (the unclipped a) (Gymnasium)"


def _f32(x: torch.Tensor) -> torch.Tensor:
    """``x`` rounded to float32 and back: a float32 operation's result from its float64 one."""
    return x.to(torch.float32).to(x.dtype)


def step(s_t: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """One step of ``MountainCarContinuous-v0``, as Gymnasium's (module docstring):
    ``velocity += force power - 0.0025 cos(3 position)``, clipped to ``+-0.07``;
    ``position += velocity``, clipped to ``[-1.2, 0.6]``; the velocity is set to 0 where the car
    stands at the left wall moving left; the result rounded to float32.

    s_t: (..., 2) float64; a_t: (...) float (the force, clipped to [-1, 1]). Returns (..., 2)
    float64 holding float32 values.
    """
    position, velocity = s_t.unbind(-1)
    a = _f32(a_t.to(s_t.dtype))
    inside = (a >= MIN_ACTION) & (a <= MAX_ACTION)  # Gymnasium keeps the float32 scalar
    force = a.clamp(MIN_ACTION, MAX_ACTION)
    is32 = (_f32(position) == position) & (_f32(velocity) == velocity)
    angle = torch.where(is32, _f32(3 * position), 3 * position)
    gravity = GRAVITY * torch.cos(angle)  # float64
    acc = torch.where(
        inside,
        _f32(_f32(force * POWER_F32) - _f32(gravity)),  # float32 - Python float: float32
        force * POWER - gravity,  # the Python bound: float64
    )
    # the float32 state: every operation rounds, the clips compare float32 values
    v32 = _f32(velocity + _f32(acc)).clamp(-MAX_SPEED_F32, MAX_SPEED_F32)
    p32 = _f32(position + v32).clamp(MIN_POSITION_F32, MAX_POSITION_F32)
    v32 = torch.where((p32 == MIN_POSITION_F32) & (v32 < 0), 0.0, v32)
    # the float64 reset state: float64 throughout, rounded when stored
    v64 = (velocity + acc).clamp(-MAX_SPEED, MAX_SPEED)
    p64 = (position + v64).clamp(MIN_POSITION, MAX_POSITION)
    v64 = torch.where((p64 == MIN_POSITION) & (v64 < 0), 0.0, v64)
    position = torch.where(is32, p32, _f32(p64))
    velocity = torch.where(is32, v32, _f32(v64))
    return torch.stack((position, velocity), dim=-1)


def terminal(s: torch.Tensor) -> torch.Tensor:
    """The goal: ``position >= float32(0.45) and velocity >= 0`` (Gymnasium's test of its float32
    values). (..., 2) -> (...)."""
    return (s[..., 0] >= GOAL_POSITION_F32) & (s[..., 1] >= GOAL_VELOCITY)


def reward(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
    """Gymnasium's reward: ``100 [terminal(s_tp1)] - 0.1 a^2``, ``a`` the float32 action before
    clipping (``math.pow`` of a float32 value squared is exact in float64). Returns (...)."""
    a = _f32(a_t.to(s_tp1.dtype))
    goal = torch.where(terminal(s_tp1), GOAL_REWARD, 0.0).to(s_tp1.dtype)
    return goal - (a * a) * ACTION_COST


def reset_states(n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` start states: position uniform(-0.6, -0.4), velocity 0; float64 (Gymnasium's reset
    array, not float32 values). (n, 2)."""
    u = torch.rand((n,), generator=generator, dtype=torch.float64)
    position = RESET_LOW + (RESET_HIGH - RESET_LOW) * u  # numpy's uniform: low + (high - low) u
    return torch.stack((position, torch.zeros_like(position)), dim=-1)


def set_state(env, s: np.ndarray) -> None:
    """Write ``s`` (2,) into Gymnasium's ``env.unwrapped.state``: as float32 where both values are
    float32 values (its state after a step), as float64 otherwise (its reset state)."""
    s = np.asarray(s, dtype=np.float64)
    is32 = bool((s.astype(np.float32).astype(np.float64) == s).all())
    env.state = s.astype(np.float32) if is32 else s.copy()


# -- compiled twins (numba): one state as 2 floats, the next state returned as a tuple -----------
@njit(cache=True, nogil=True, fastmath=False)
def _f32_nb(x):
    return np.float64(np.float32(x))


@njit(cache=True, nogil=True, fastmath=False)
def step_nb(position, velocity, a):
    """:func:`step` for one state: ``(position, velocity)`` of the next."""
    a = _f32_nb(a)
    force = min(max(a, MIN_ACTION), MAX_ACTION)
    is32 = _f32_nb(position) == position and _f32_nb(velocity) == velocity
    angle = _f32_nb(3 * position) if is32 else 3 * position
    gravity = GRAVITY * math.cos(angle)
    if MIN_ACTION <= a <= MAX_ACTION:
        acc = _f32_nb(_f32_nb(force * POWER_F32) - _f32_nb(gravity))
    else:
        acc = force * POWER - gravity
    if is32:
        velocity = _f32_nb(velocity + _f32_nb(acc))
        velocity = min(max(velocity, -MAX_SPEED_F32), MAX_SPEED_F32)
        position = _f32_nb(position + velocity)
        position = min(max(position, MIN_POSITION_F32), MAX_POSITION_F32)
        if position == MIN_POSITION_F32 and velocity < 0:
            velocity = 0.0
        return position, velocity
    velocity = min(max(velocity + acc, -MAX_SPEED), MAX_SPEED)
    position = min(max(position + velocity, MIN_POSITION), MAX_POSITION)
    if position == MIN_POSITION and velocity < 0:
        velocity = 0.0
    return _f32_nb(position), _f32_nb(velocity)


@njit(cache=True, nogil=True, fastmath=False)
def terminal_nb(position, velocity):
    """:func:`terminal` of one state."""
    return position >= GOAL_POSITION_F32 and velocity >= GOAL_VELOCITY


@njit(cache=True, nogil=True, fastmath=False)
def reward_nb(position, velocity, a, position_next, velocity_next):
    """:func:`reward` of one transition."""
    a = _f32_nb(a)
    goal = GOAL_REWARD if terminal_nb(position_next, velocity_next) else 0.0
    return goal - (a * a) * ACTION_COST


# -- success and a controller (NumPy: Gymnasium's own episodes) -----------------------------------
def success(positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """Whether an episode reaches the goal within 999 steps: some state among its first 999 after
    the start is terminal (:func:`terminal`'s test).

    positions, velocities: (..., T) the internal state along the episode (the states after each
    of its steps; an episode that reached the goal ends there). Returns (...) bool.
    """
    positions, velocities = np.asarray(positions), np.asarray(velocities)
    if positions.shape != velocities.shape:
        raise ValueError(f"success needs one shape, got {positions.shape}, {velocities.shape}")
    p, v = positions[..., :EPISODE_STEPS], velocities[..., :EPISODE_STEPS]
    return ((p >= GOAL_POSITION_F32) & (v >= GOAL_VELOCITY)).any(-1)


def controller(obs: np.ndarray, force: float = 1.0) -> np.ndarray:
    """An energy-pumping controller of Gymnasium's observation ``(position, velocity)`` (..., 2):
    push with the velocity, ``a = force sign(velocity)`` (left at rest, so a car at rest backs up
    the left slope first), as (..., 1) float32 in ``[-1, 1]`` (Gymnasium's action shape).

    The push's power ``force 0.0015 |velocity|`` is never negative, so the car's energy
    ``velocity^2 / 2 + 0.0025 sin(3 position) / 3`` grows (in the continuous-time picture of the
    step) until the car clears the hill: measured in Gymnasium, the goal in 80 steps on average
    (86 at most) from reset seeds 0..99, a return of 92.0 (``force=0.5``: 156 steps, 96.1).
    """
    if not 0 < force <= MAX_ACTION:
        raise ValueError(f"force must be in (0, 1], got {force}")
    velocity = np.asarray(obs)[..., 1]
    a = np.where(velocity > 0, force, -force)
    return a.astype(np.float32)[..., None]


ENV = Env(
    name="mountaincar_continuous",
    gym_id="MountainCarContinuous-v0",
    state_names=("position", "velocity"),
    action_names=("force",),
    success="goal",
    reward_definition=REWARD_DEFINITION,
    step=step,
    reward=reward,
    terminal=terminal,
    reset_states=reset_states,
    probe=Probe(
        variable=0, low=MIN_POSITION, high=MAX_POSITION, fixed=(0.0, 0.0), label="position (m)"
    ),
    get_state=state_of,
    set_state=set_state,
    jit_step=step_nb,
    jit_reward=reward_nb,
    jit_terminal=terminal_nb,
    reward_max=GOAL_REWARD,  # the goal step with no force
    action_bounds=(MIN_ACTION, MAX_ACTION),
)


# -- the method's view: a grid of forces (qmax.envs.grid) -----------------------------------------
GRID = grid.values(ENV.action_bounds)  # 21 forces -1.0, -0.9, .., 1.0 (as float32)


@njit(cache=True, nogil=True, fastmath=False)
def grid_step_nb(position, velocity, a):
    """:func:`step_nb` at the grid force ``GRID[a]``."""
    return step_nb(position, velocity, GRID[a])


@njit(cache=True, nogil=True, fastmath=False)
def grid_reward_nb(position, velocity, a, position_next, velocity_next):
    """:func:`reward_nb` at the grid force ``GRID[a]``."""
    return reward_nb(position, velocity, GRID[a], position_next, velocity_next)


ON_GRID = grid.view(
    ENV,
    GRID,
    jit_step=grid_step_nb,
    jit_reward=grid_reward_nb,
    jit_terminal=terminal_nb,
    jit_box_step=step_nb,
    jit_box_reward=reward_nb,
)
