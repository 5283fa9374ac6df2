"""The project's enumerations and naming conventions, in one module that imports nothing heavy.

The configuration schema (:mod:`qmax.experiment.config`) and the analysis (:mod:`qmax.analysis`) read their
choices here, so that neither loads torch, numba or gymnasium; the modules that implement a
choice check at import (or in a test) that their own table has exactly these names.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]  # the checkout: conf/, src/, mlflow.db

# -- what the config can choose ----------------------------------------------------------------
MODES = ("baseline", "max", "fqi")  # target modes, in the figures' order (qmax.loop.modes)
ENVS = ("cartpole", "acrobot", "mountaincar")  # environments with equations (qmax.envs)
# environments known only through Gymnasium (no equations here): the learned model only, scored
# by running Gymnasium itself (qmax.envs.lunarlander; the box2d extra)
OBSERVED_ENVS = ("lunarlander",)
# a continuous action, run on a grid of candidate actions (qmax.envs.GRIDDED)
GRIDDED_ENVS = ("pendulum", "mountaincar_continuous")
NO_ENV = "none"  # env=none: a user's dataset without equations (qmax.envs.logged)
ENV_NAMES = (*ENVS, *OBSERVED_ENVS, *GRIDDED_ENVS, NO_ENV)  # the `env` config group's options
DYNAMICS = ("equations", "learned")  # rollout models
ACTIVATIONS = ("relu", "tanh")  # the Q-network's hidden activation (qmax.method.networks)
ACTION_INPUT, PER_ACTION = "action_input", "per_action"
HEADS = (ACTION_INPUT, PER_ACTION)  # network.head: [s, a] -> Q(s, a), or s -> Q(s, .)
BACKENDS = ("torch", "numba")  # plain tensor ops, or compiled kernels where they apply
RESUME = ("auto", "wait", "never")
TARGET_ACTIONS = ("data", "all")  # targets for the logged action only, or for every action
# targets.max: how max mode combines the iterations' rollout values (qmax.method.targets): the paper's
# point-wise max, the best policy's values, the max over a window, a decayed max
MAX_RULES = ("pointwise", "best_policy", "window", "decayed")
DATASETS = ("random_policy", "controller", "file", "minari")  # the dataset sources
# the data regimes: `dataset` options that name a source's settings per env (random is
# random_policy itself; the others conf/dataset/regime/<env>_<regime>.yaml, qmax.data.behaviour)
DATA_REGIMES = ("random", "medium", "expert", "mixed")
# dynamics=learned (qmax.models.learned)
MODEL_ACTIVATIONS = ("relu", "tanh", "silu")
MODEL_REWARDS = ("known", "learned")
MODEL_TERMINATIONS = ("known", "learned")
MODEL_ANGLES = (
    "raw",
    "sincos",
)  # dynamics.angles: the env's periodic state variables as numbers / angles
MEMBERS_USE = ("mean", "random_step", "random_rollout")
MODEL_LOSSES = ("mse", "gaussian_nll")  # dynamics.loss: deterministic or probabilistic members
PESSIMISM = ("none", "min_members", "penalty")

# -- what a run writes and the analysis reads --------------------------------------------------
# the offline metrics a selection may maximise
SELECT_BY = ("policy_value", "model_survival", "policy_value_select")
CHECKPOINT = "checkpoints/q_iter_{:03d}.pt"  # Q_i's state_dict, one per iteration
PROBE = "probe/probe_iter_{:03d}.npz"  # Figure 1's targets of iteration i
PROBE_GRID = "probe/grid.npz"  # the probed values, variable and actions
RESUME_ARTIFACT = "resume/state.pt"  # what continuing an interrupted run needs
# a peer's run (another library's algorithm on a run's transitions, scored by our evaluator:
# qmax.interop.peers): this tag names the library; its `mode` tag is e.g. d3rlpy-dqn
PEER_TAG = "qmax.peer"


def probe_iterations(available: Sequence[int], count: int = 4) -> list[int]:
    """``count`` iterations evenly spread over ``available`` (first and last included): the
    iterations whose probe targets Figure 1 draws by default (a run computes them for
    ``range(iterations)``; the analysis picks them from the iterations a run logged)."""
    avail = sorted({int(i) for i in available})
    if len(avail) <= count:
        return avail
    picks = {round(j * (len(avail) - 1) / (count - 1)) for j in range(count)}
    return [avail[j] for j in sorted(picks)]
