"""What the loop computes, as plain values: built once from the typed config by the runner (the
only reader of the config), then passed down. Nothing here imports the config module at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from qmax.experiment.config import QmaxConfig


@dataclass(frozen=True)
class NetworkSettings:
    hidden: tuple[int, ...]  # hidden layer sizes of Q
    activation: str  # relu | tanh
    head: str  # action_input | per_action
    normalize: bool  # standardised inputs and targets (qmax.method.networks.Normalizer)
    average: int  # pi_i is greedy on the mean of the last `average` fitted networks


@dataclass(frozen=True)
class FitSettings:
    lr: float  # Adam
    betas: tuple[float, float]
    eps: float
    batch_size: int
    val_fraction: float  # the train/validation split, drawn once per run
    patience: int  # early stopping
    max_epochs: int
    warm_start: bool  # Q_{i+1} starts from Q_i (else a fresh initialisation)


@dataclass(frozen=True)
class FqiSettings:
    """The remedies of the bootstrapped targets (their plain values unless ``mode=fqi``)."""

    double: bool  # clipped double Q: a second network Q^B
    clip: bool  # targets clipped to the returns the rewards allow
    target_every: int  # Q^- refreshed every this many iterations (1: Q^- = Q_i)
    cql_alpha: float  # the CQL term of the fit's loss (0: none)
    running_max: bool  # point-wise max of the bootstrapped targets over the iterations


@dataclass(frozen=True)
class EvalSettings:
    simulator: bool  # success rate on the environment's equations (else offline metrics only)
    episodes: int | None  # with a simulator: episodes from the reset distribution
    steps: int  # episode length (also model_survival's)
    seed: int | None  # with a simulator: the start states' seed
    probe_points: int  # Figure 1's probe states
    probe_all: bool  # the probe's targets at every iteration in every mode
    survival: bool  # log model_survival (resolved from eval.survival: see `Settings.of`)
    probe_every: int | None  # the probe at iterations 0, k, 2k, .. and the last (0: never)
    survival_every: int | None  # model_survival at iterations 0, k, 2k, .. and the last
    survival_starts: int | None  # model_survival from the first this many episode starts
    select_horizon: int | None  # policy_value_select's horizon (None: not logged)
    select_gamma: float  # ... and its discount


@dataclass(frozen=True)
class MaxRuleSettings:
    """How max mode combines the iterations' rollout values (``targets.max``, :mod:`qmax.method.targets`)."""

    name: str  # a name of qmax.choices.MAX_RULES
    window: int  # window: the iterations looked back over
    decay: float  # decayed: the running max's excess kept per iteration


@dataclass(frozen=True)
class PolicySettings:
    """The acting policy: greedy on Q, or a distilled classifier (``policy.distill``), or with
    ``policy.actor`` a deterministic actor (a continuous action's grid view)."""

    distill: bool
    patience: int  # the classifier's (the actor's) early stopping
    actor: bool = False
    # policy.acting_states: M states where pi_i acts join the policy's fit (qmax.loop.acting)
    acting_states: int | None = None


@dataclass(frozen=True)
class Settings:
    """Everything :func:`qmax.loop.run_loop` reads."""

    mode: str  # a name of qmax.loop.modes.MODES
    seed: int  # the run's split, initialisation and mini-batch order
    iterations: int
    backend: str  # numba | torch (qmax.method.backends)
    horizon: int  # rollout horizon K
    gamma: float
    all_actions: bool  # targets.actions=all: a target for every action of every dataset state
    data_returns: bool  # targets.data_returns: the logged K-step returns in max mode's running max
    cloned_policy: bool  # targets.cloned_policy: a cloned behaviour policy's rollouts in it too
    random_rollouts: bool  # targets.random_rollouts: uniformly random actions' rollouts in it too
    network: NetworkSettings
    fit: FitSettings
    fqi: FqiSettings
    eval: EvalSettings
    max_rule: MaxRuleSettings  # mode=max: targets.max
    policy: PolicySettings

    @classmethod
    def of(cls, cfg: QmaxConfig) -> Settings:
        """The loop's settings from the typed, validated config."""
        n, f, q, e = cfg.network, cfg.fit, cfg.fqi, cfg.eval
        return cls(
            mode=str(cfg.mode),
            seed=cfg.seed,
            iterations=cfg.iterations,
            backend=str(cfg.backend),
            horizon=cfg.rollout.horizon,
            gamma=cfg.rollout.gamma,
            all_actions=str(cfg.targets.actions) == "all",
            data_returns=bool(cfg.targets.data_returns),
            cloned_policy=bool(cfg.targets.cloned_policy),
            random_rollouts=bool(cfg.targets.random_rollouts),
            network=NetworkSettings(
                tuple(n.hidden), str(n.activation), str(n.head), n.normalize, n.average
            ),
            fit=FitSettings(
                lr=cfg.optimizer.lr,
                betas=tuple(cfg.optimizer.betas),
                eps=cfg.optimizer.eps,
                batch_size=f.batch_size,
                val_fraction=f.val_fraction,
                patience=f.patience,
                max_epochs=f.max_epochs,
                warm_start=f.warm_start,
            ),
            fqi=FqiSettings(q.double, q.clip, q.target_every, q.cql_alpha, q.running_max),
            eval=EvalSettings(
                simulator=e.simulator,
                episodes=e.episodes,
                steps=e.steps,
                seed=e.seed,
                probe_points=e.probe_points,
                probe_all=e.probe_all,
                survival=survival_logged(e.survival, str(cfg.dynamics.name), e.simulator),
                probe_every=e.probe_every,
                survival_every=e.survival_every,
                survival_starts=e.survival_starts,
                select_horizon=e.select_horizon,
                select_gamma=cfg.rollout.gamma if e.select_gamma is None else e.select_gamma,
            ),
            max_rule=MaxRuleSettings(str(cfg.targets.max), cfg.targets.window, cfg.targets.decay),
            policy=PolicySettings(
                cfg.policy.distill,
                cfg.policy.patience,
                bool(cfg.policy.actor),
                cfg.policy.acting_states,
            ),
        )


def survival_logged(survival: bool | None, dynamics: str, simulator: bool) -> bool:
    """Whether the runs log ``model_survival``: ``eval.survival`` when set; when null (the default),
    only where it says more than the success rate: a learned model (``dynamics=learned``), or no
    simulator (``eval=none``). Under the environment's own equations with a simulator it is the
    evaluation again from other start states (the logged resets, drawn from the same reset
    distribution), at the cost of another evaluation (13 % of the paper sweep)."""
    if survival is not None:
        return survival
    return dynamics != "equations" or not simulator
