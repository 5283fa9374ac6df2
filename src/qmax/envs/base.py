"""What an environment supplies to the learner, as data plus pure functions (gymnax-style).

An :class:`Env` bundles one environment's definition: its dimensions and names, the batched
float64 torch functions ``step``, ``reward`` and ``terminal`` (the rollout model ``M``/``R`` of
``dynamics=equations``), their compiled (numba) twins for the kernels, the reset distribution,
what success means, the Figure-1 probe, and how to read and write the state of the matching
Gymnasium environment (data collection and verification). The learner asks an ``Env`` for these
and never names a particular environment.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

SUCCESS = (
    "survive",
    "goal",
    "return",
    "upright",
)  # survive: non-terminal for eval.steps steps; goal: terminal within them; return: the
# episode's return in Gymnasium itself at least Env.success_return; upright: the pendulum's, upright
# and still in each of the episode's last Env.settle_steps states (Env.settled)


@dataclass(frozen=True)
class Probe:
    """Figure 1's probe: state variable ``variable`` swept over ``[low, high]``, the others at
    ``fixed`` (a full state vector whose entry ``variable`` is ignored)."""

    variable: int
    low: float
    high: float
    fixed: tuple[float, ...]
    label: str  # axis label of the swept variable

    def states(self, points: int) -> torch.Tensor:
        """``points`` states evenly spaced along the swept variable: (P, d) float64."""
        s = torch.tensor(self.fixed, dtype=torch.float64).repeat(points, 1)
        s[:, self.variable] = torch.linspace(self.low, self.high, points, dtype=torch.float64)
        return s


@dataclass(frozen=True)
class Env:
    """One environment's definition (see the module docstring). Instances live in the env modules."""

    name: str  # the `env` config group's option
    gym_id: str  # gymnasium.make id: data collection and verification
    state_names: tuple[str, ...]  # internal state variables, in order
    action_names: tuple[str, ...]  # action a is action_names[a]; continuous: the dimension's name
    success: str  # one of SUCCESS
    reward_definition: str  # the reward in words (dataset cache metadata, docs)
    step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (N, d), (N,) -> (N, d)
    reward: Callable[
        [torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor
    ]  # s_t, a_t, s_tp1 -> (N,)
    terminal: Callable[[torch.Tensor], torch.Tensor]  # (N, d) -> (N,) bool
    reset_states: Callable[[int, torch.Generator], torch.Tensor]  # n, generator -> (n, d)
    probe: Probe
    get_state: Callable[[Any], np.ndarray]  # gymnasium env.unwrapped -> (d,) float64
    set_state: Callable[[Any, np.ndarray], None]  # write (d,) float64 into env.unwrapped
    # compiled twins (numba, one state at a time, as d floats s_0 .. s_{d-1}: the kernels keep a
    # row's state in registers): step(*s, a) -> next state (tuple of d floats),
    # reward(*s, a, *s_next) -> float, terminal(*s) -> bool
    jit_step: Any
    jit_reward: Any
    jit_terminal: Any
    # optional split of jit_step for the kernels: prepare(*s) -> a tuple of what the step needs
    # that does not depend on the action (cart-pole: sin and cos of the pole angle), computed for
    # every lane before the greedy pass (the libm calls together, outside the vector code), and
    # step_prepared(*s, a, p) -> the next state, with step(*s, a) == step_prepared(*s, a,
    # prepare(*s)) bit for bit. None: the kernels call jit_step
    jit_prepare: Any = None
    jit_step_prepared: Any = None
    # an upper bound of the reward of any transition (None: none known). It lets max mode stop a
    # rollout whose value can no longer exceed the running max (the same numbers, fewer steps)
    reward_max: float | None = None
    # Gymnasium observation -> internal state, for an exported controller: the name of a
    # conversion in qmax.interop.export (``identity``: the observation is the state, as float32)
    observation: str = "identity"
    # False for the environment of a user's dataset (env=none): no step, reward, terminal,
    # reset distribution or Gymnasium twin; only the dimensions, names and probe are real
    equations: bool = True
    # the state variables that are angles wrapped into [-pi, pi] (acrobot's theta1, theta2): a
    # learned model with dynamics.angles=sincos takes them as (sin, cos) and wraps them
    periodic: tuple[int, ...] = ()
    # True for a problem known only through Gymnasium (LunarLander: a physics engine, no
    # equations here): its data are Gymnasium's own, the state being the observation (float32
    # values as float64) and r_t Gymnasium's reward; the rollouts need the learned model (reward
    # and termination learned too), and success is scored by running Gymnasium itself
    # (qmax.method.evaluate.in_gymnasium). Implies equations=False
    observed: bool = False
    success_return: float | None = None  # success="return": the episode return that succeeds
    # a continuous (box) action: the interval [low, high] of its one dimension (None: discrete,
    # n_actions of them). Its step takes a float action a_t (...), action_names holds the
    # dimension's name, and n_actions raises (no discrete code may count it as one action)
    action_bounds: tuple[float, float] | None = None
    # the grid view of a continuous env (qmax.envs.grid): discrete action a is the box action
    # action_values[a] (a float32 value), which is what Gymnasium is sent for it; None otherwise
    action_values: tuple[float, ...] | None = None
    # a grid view's compiled twins at a box action u (float64), for an actor's rollouts
    # (qmax.compiled.actor): jit_box_step(*s, u) -> next state, jit_box_reward(*s, u, *s_next)
    # (None: none, its actor's rollouts run on torch)
    jit_box_step: Any = None
    jit_box_reward: Any = None
    # success="upright": settled(s) (N, d) -> (N,) bool, whether a state is settled (the
    # pendulum: upright and still), and an episode succeeds when its last settle_steps states are
    settled: Callable[[torch.Tensor], torch.Tensor] | None = None
    settle_steps: int = 0

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def continuous(self) -> bool:
        """Whether the action is a float in :attr:`action_bounds` rather than an index."""
        return self.action_bounds is not None

    @property
    def n_actions(self) -> int:
        if self.continuous:
            low, high = self.action_bounds
            raise ValueError(
                f"{self.name}: the action is continuous (a {self.action_names[0]} in [{low}, "
                f"{high}]), so it has no number of actions: this code needs a discrete env"
            )
        return len(self.action_names)

    def gym_action(self, a: int):
        """What Gymnasium is sent for action ``a``: the index, or for a grid view the box
        action ``np.array([action_values[a]], float32)``."""
        if self.action_values is None:
            return int(a)
        return np.array([self.action_values[int(a)]], dtype=np.float32)

    def probe_grid(self, points: int) -> dict[str, np.ndarray]:
        """What a run logs of Figure 1's probe (``probe/grid.npz``): the ``points`` swept values,
        the variable, its axis label, the actions and their names."""
        values = self.probe.states(points)[:, self.probe.variable]
        return {
            "values": values.numpy(),
            "variable": np.array(self.state_names[self.probe.variable]),
            "label": np.array(self.probe.label),
            "actions": np.arange(self.n_actions),
            "action_names": np.array(self.action_names),
        }

    def __post_init__(self):
        if self.success not in SUCCESS:
            raise ValueError(f"{self.name}: success must be one of {SUCCESS}, got {self.success!r}")
        if (self.success == "return") != (self.success_return is not None):
            raise ValueError(f"{self.name}: success='return' and success_return go together")
        if (self.success == "upright") != (self.settled is not None and self.settle_steps > 0):
            raise ValueError(f"{self.name}: success='upright' needs settled and settle_steps > 0")
        if self.action_values is not None and len(self.action_values) != len(self.action_names):
            raise ValueError(f"{self.name}: one action value per action name")
        if self.observed and self.equations:
            raise ValueError(f"{self.name}: an observed environment has no equations")
        if self.continuous:
            bounds = self.action_bounds
            if len(bounds) != 2 or not all(np.isfinite(bounds)) or not bounds[0] < bounds[1]:
                raise ValueError(
                    f"{self.name}: action_bounds must be finite (low, high) with low < high, "
                    f"got {bounds!r}"
                )
            if len(self.action_names) != 1:
                raise ValueError(
                    f"{self.name}: a continuous action has one dimension, so one name in "
                    f"action_names, got {self.action_names!r}"
                )


def state_of(env) -> np.ndarray:
    """The internal state of a classic-control Gymnasium env (``env.unwrapped``): (d,) float64."""
    return np.array(env.state, dtype=np.float64)


def set_state_of(env, s: np.ndarray) -> None:
    """Write ``s`` (d,) into a classic-control Gymnasium env's ``state``, as float64."""
    env.state = np.array(s, dtype=np.float64)
