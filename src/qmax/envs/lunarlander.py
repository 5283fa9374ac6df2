"""Lunar lander (Gymnasium ``LunarLander-v3``, discrete): a problem known only through Gymnasium.

Its dynamics are a Box2D physics engine (contacts, legs, a random terrain and the engines'
dispersion), so this project has no equations for it: the state is Gymnasium's observation

    (x, y, vx, vy, angle, angular velocity, left leg contact, right leg contact)

(float32 values, held as float64), the data's reward is Gymnasium's own (the shaping
``-100 |(x, y)| - 100 |(vx, vy)| - 100 |angle| + 10 (left + right contact)`` minus its previous
value, 0.3 per frame of the main engine and 0.03 of a side engine, replaced by -100 on a crash or
a flight off the screen and by +100 when the lander comes to rest), and the rollouts run on the
learned model with its reward and termination learned (a crash and a landing are contact events
that no formula of the observation gives). Success is scored by Gymnasium itself: an episode of
up to ``eval.steps`` (1,000: its time limit) whose return reaches 200, the environment's
``reward_threshold`` (:func:`qmax.method.evaluate.in_gymnasium`).

Needs the ``box2d`` extra (``box2d==2.3.10`` and ``pygame-ce``: Gymnasium's box2d package
imports pygame) only where Gymnasium is run: data collection and evaluation.
"""

from __future__ import annotations

from qmax.envs.base import Env, Probe
from qmax.envs.logged import missing

NAME = "lunarlander"
GYM_ID = "LunarLander-v3"
RETURN_THRESHOLD = 200.0  # gymnasium.spec("LunarLander-v3").reward_threshold

REWARD_DEFINITION = (
    "Gymnasium's LunarLander-v3 reward (shaping difference, engine fuel, -100 crash, "
    "+100 at rest), as logged"
)

_NEEDS = "dynamics=learned with dynamics.reward=learned and dynamics.termination=learned"


def _no(what: str):
    return missing(NAME, what, _NEEDS)


ENV = Env(
    name=NAME,
    gym_id=GYM_ID,
    state_names=(
        "x",
        "y",
        "vx",
        "vy",
        "angle",
        "angular velocity",
        "left contact",
        "right contact",
    ),  # fmt: skip
    action_names=("nothing", "left engine", "main engine", "right engine"),
    success="return",
    reward_definition=REWARD_DEFINITION,
    step=_no("transition equations (step)"),
    reward=_no("reward formula"),
    terminal=_no("termination bounds"),
    reset_states=_no("reset distribution (Gymnasium's reset seeds give the evaluation's starts)"),
    # Figure 1: the horizontal position across the screen, hovering at mid height, still and level
    probe=Probe(
        variable=0,
        low=-1.0,
        high=1.0,
        fixed=(0.0, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        label="x (screen half-widths)",
    ),  # fmt: skip
    get_state=_no("internal state to read (the state is the observation)"),
    set_state=_no("internal state to write"),
    jit_step=None,
    jit_reward=None,
    jit_terminal=None,
    equations=False,
    observed=True,
    success_return=RETURN_THRESHOLD,
)
