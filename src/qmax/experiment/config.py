"""The configuration schema, its range checks, and the typed config object passed down.

The dataclasses are the structured schema that ``src/main.py`` registers in Hydra's ConfigStore:
Hydra rejects a wrong type, an unknown key or an unknown enum value while composing. Ranges
(a positive horizon, gamma in (0, 1], ...) are checked by :func:`validate`, before any work and
before any MLflow run exists. The values themselves live in ``conf/``; ``MISSING`` here means
"the YAML must set it". This module does not import Hydra.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from qmax import choices
from qmax.choices import ACTION_INPUT, DYNAMICS, NO_ENV


def _choices(name: str, values) -> type[StrEnum]:
    """A string enum of ``values`` (defined once, in :mod:`qmax.choices`)."""
    return StrEnum(name, {v: v for v in values})


# Enumerations, from qmax.choices. The target mode and the dataset source are plain strings
# checked by `validate` against choices.MODES and choices.DATASETS, so that a mode or a source is
# added without touching this schema.
EnvName = _choices("EnvName", choices.ENV_NAMES)
Activation = _choices("Activation", choices.ACTIVATIONS)
NetworkHead = _choices("NetworkHead", choices.HEADS)
Backend = _choices("Backend", choices.BACKENDS)
Resume = _choices("Resume", choices.RESUME)
ModelActivation = _choices("ModelActivation", choices.MODEL_ACTIVATIONS)
ModelReward = _choices("ModelReward", choices.MODEL_REWARDS)
MembersUse = _choices("MembersUse", choices.MEMBERS_USE)
Pessimism = _choices("Pessimism", choices.PESSIMISM)
TargetActions = _choices("TargetActions", choices.TARGET_ACTIONS)
MaxRule = _choices("MaxRule", choices.MAX_RULES)
ModelTermination = _choices("ModelTermination", choices.MODEL_TERMINATIONS)
ModelAngles = _choices("ModelAngles", choices.MODEL_ANGLES)

# Keys that say where results go, not what is computed: left out of a run's identity (its run
# key) and of its name. Defined here once; the runner and the entry point both use it.
NON_IDENTITY_KEYS = ("tracking", "resume", "dataset.cache_dir")
# Keys added after runs were logged: left out of a run's identity and params while they are
# unset (None), so that every earlier run keeps its run key.
ADDED_KEYS = (
    "dataset.controller", "dataset.epsilon", "dataset.random_part",
    "eval.probe_every", "eval.survival_every", "eval.survival_starts", "dynamics.angles",
    "dynamics.weight_decay", "dynamics.elites", "dynamics.loss", "targets.data_returns",
    "targets.cloned_policy", "policy.actor", "targets.random_rollouts", "policy.acting_states",
)  # fmt: skip


@dataclass
class EnvConfig:
    name: EnvName = MISSING  # type: ignore[valid-type]


@dataclass
class DynamicsConfig:
    name: str = MISSING
    # dynamics=learned only (None under dynamics=equations; conf/dynamics/learned.yaml sets them)
    seed: int | None = None
    members: int | None = None
    hidden: list[int] | None = None
    activation: ModelActivation | None = None
    lr: float | None = None
    batch_size: int | None = None
    max_epochs: int | None = None
    patience: int | None = None
    val_fraction: float | None = None
    reward: ModelReward | None = None
    termination: ModelTermination | None = None
    members_use: MembersUse | None = None
    pessimism: Pessimism | None = None
    penalty: float | None = None
    error_horizon: int | None = None
    reward_clip: bool | None = None
    # the env's periodic state variables (qmax.envs.Env.periodic): None or raw: real numbers;
    # sincos: (sin, cos) inputs, wrapped change and next state (qmax.models.learned.angles)
    angles: ModelAngles | None = None
    weight_decay: float | None = None  # L2 on the members' weights (None: 0)
    elites: int | None = None  # keep this many members of lowest held-out error (None: all)
    loss: str | None = None  # mse | gaussian_nll: the members' training loss (None: mse)


@dataclass
class NetworkConfig:
    hidden: list[int] = MISSING
    activation: Activation = MISSING  # type: ignore[valid-type]
    head: NetworkHead = MISSING  # type: ignore[valid-type]
    normalize: bool = MISSING
    average: int = MISSING


@dataclass
class OptimizerConfig:
    lr: float = MISSING
    betas: list[float] = MISSING
    eps: float = MISSING


@dataclass
class FitConfig:
    batch_size: int = MISSING
    val_fraction: float = MISSING
    patience: int = MISSING
    max_epochs: int = MISSING
    warm_start: bool = MISSING


@dataclass
class RolloutConfig:
    horizon: int = MISSING
    gamma: float = MISSING


@dataclass
class EvalConfig:
    simulator: bool = MISSING  # false (eval=none): no success rate, only the offline metrics
    episodes: int | None = None  # None only without a simulator
    steps: int = MISSING
    seed: int | None = None  # None only without a simulator
    probe_points: int = MISSING
    probe_all: bool = MISSING  # true: the probe's targets at every iteration in every mode
    # model_survival: None (auto) only where it is more than the evaluation again
    # (qmax.loop.settings.survival_logged); true / false: always / never
    survival: bool | None = None
    # the diagnostics' schedule (None: every iteration that needs them, as the paper's runs):
    # the probe's targets every this many iterations and the last (0: never), model_survival
    # likewise (every >= 1), from at most this many of the data's episode starts (the first)
    probe_every: int | None = None
    survival_every: int | None = None
    survival_starts: int | None = None
    # policy_value_select: the episode starts' rollout value at this horizon (None: not logged)
    select_horizon: int | None = None
    select_gamma: float | None = None  # its discount (None: rollout.gamma)


@dataclass
class DatasetConfig:
    name: str = MISSING  # the source: one of qmax.choices.DATASETS (checked by `validate`)
    size: int | None = None  # random_policy, controller: to collect; file, minari: at most
    seed: int | None = None  # random_policy, controller only
    controller: str | None = None  # controller only: builtin:NAME or a TorchScript file
    epsilon: float | None = None  # controller only: the share of uniformly random actions
    random_part: float | None = None  # controller only: the first share from the random policy
    path: str | None = None  # file only
    id: str | None = None  # minari only
    n_actions: int | None = None  # file, minari with env=none: A (None: max(a_t) + 1 / Discrete.n)
    cache_dir: str = MISSING


@dataclass
class TargetsConfig:
    actions: TargetActions = MISSING  # type: ignore[valid-type]
    max: MaxRule = MISSING  # type: ignore[valid-type]
    window: int = MISSING  # targets.max=window only
    decay: float = MISSING  # targets.max=decayed only
    # mode=max, targets.max=pointwise: the data's own logged K-step returns join the running max
    # as one more lower bound (qmax.method.targets.logged_returns); None: false
    data_returns: bool | None = None
    # mode=max, targets.max=pointwise: the rollouts of a policy cloned from the logged actions
    # join the running max from iteration 0 (None: false)
    cloned_policy: bool | None = None
    # mode=max, targets.max=pointwise: the rollouts of uniformly random actions join the running
    # max from iteration 0 (None: false)
    random_rollouts: bool | None = None


@dataclass
class PolicyConfig:
    distill: bool = MISSING
    patience: int = MISSING  # policy.distill=true only
    # policy.distill=true on a continuous action: the distilled policy is a deterministic actor
    # (None: false, the classifier)
    actor: bool | None = None
    # policy.distill=true: M states where the policy acts, labelled with its one-step
    # improvement, join the policy's fit each iteration (None: none)
    acting_states: int | None = None


@dataclass
class FqiConfig:
    double: bool = MISSING
    clip: bool = MISSING
    target_every: int = MISSING
    cql_alpha: float = MISSING
    running_max: bool = MISSING


@dataclass
class TrackingConfig:
    uri: str | None = None
    experiment: str = MISSING
    claim_settle_s: float = 3.0


@dataclass
class QmaxConfig:
    mode: str = MISSING  # one of qmax.choices.MODES (checked by `validate`)
    env: EnvConfig = field(default_factory=EnvConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    fqi: FqiConfig = field(default_factory=FqiConfig)
    targets: TargetsConfig = field(default_factory=TargetsConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    variant: str | None = None
    seed: int = MISSING
    iterations: int = MISSING
    resume: Resume = MISSING
    backend: Backend = MISSING
    threads: int = MISSING


# dynamics=learned: keys that must be set, with their ranges (under equations they stay None)
_LEARNED_RULES: list[tuple[str, Any, str]] = [
    ("dynamics.seed", lambda v: v is not None, "an integer"),
    ("dynamics.members", lambda v: v >= 1, "an integer >= 1"),
    (
        "dynamics.hidden",
        lambda v: len(v) >= 1 and all(h >= 1 for h in v),
        "a non-empty list of sizes >= 1",
    ),
    ("dynamics.activation", lambda v: v is not None, "one of relu, tanh, silu"),
    ("dynamics.lr", lambda v: v > 0, "a number > 0"),
    ("dynamics.batch_size", lambda v: v >= 1, "an integer >= 1"),
    ("dynamics.max_epochs", lambda v: v >= 1, "an integer >= 1"),
    ("dynamics.patience", lambda v: v >= 1, "an integer >= 1"),
    ("dynamics.val_fraction", lambda v: 0 < v < 1, "a number in (0, 1)"),
    ("dynamics.reward", lambda v: v is not None, "one of known, learned"),
    ("dynamics.termination", lambda v: v is not None, "one of known, learned"),
    ("dynamics.members_use", lambda v: v is not None, "one of mean, random_step, random_rollout"),
    ("dynamics.pessimism", lambda v: v is not None, "one of none, min_members, penalty"),
    ("dynamics.penalty", lambda v: v >= 0, "a number >= 0"),
    ("dynamics.error_horizon", lambda v: v >= 1, "an integer >= 1"),
    ("dynamics.reward_clip", lambda v: v is not None, "true or false"),
]


class ConfigError(ValueError):
    """A configuration value outside its allowed range; the message names key and range."""


# (key, predicate, allowed values in words)
_RULES: list[tuple[str, Any, str]] = [
    ("seed", lambda v: v >= 0, "an integer >= 0"),
    ("iterations", lambda v: v >= 1, "an integer >= 1"),
    ("threads", lambda v: v >= 1, "an integer >= 1"),
    ("dynamics.name", lambda v: v in DYNAMICS, f"one of {list(DYNAMICS)}"),
    (
        "network.hidden",
        lambda v: len(v) >= 1 and all(h >= 1 for h in v),
        "a non-empty list of sizes >= 1",
    ),
    ("network.average", lambda v: v >= 1, "an integer >= 1"),
    ("optimizer.lr", lambda v: v > 0, "a number > 0"),
    (
        "optimizer.betas",
        lambda v: len(v) == 2 and all(0 <= b < 1 for b in v),
        "two numbers in [0, 1)",
    ),
    ("optimizer.eps", lambda v: v > 0, "a number > 0"),
    ("fit.batch_size", lambda v: v >= 1, "an integer >= 1"),
    ("fit.val_fraction", lambda v: 0 < v < 1, "a number in (0, 1)"),
    ("fit.patience", lambda v: v >= 1, "an integer >= 1"),
    ("fit.max_epochs", lambda v: v >= 1, "an integer >= 1"),
    ("rollout.horizon", lambda v: v >= 1, "an integer >= 1"),
    ("rollout.gamma", lambda v: 0 < v <= 1, "a number in (0, 1]"),
    ("eval.episodes", lambda v: v is None or v >= 1, "an integer >= 1"),
    ("eval.steps", lambda v: v >= 1, "an integer >= 1"),
    ("eval.seed", lambda v: v is None or v >= 0, "an integer >= 0"),
    ("eval.probe_points", lambda v: v >= 2, "an integer >= 2"),
    ("dataset.size", lambda v: v is None or v >= 10, "an integer >= 10 (or null: all rows)"),
    ("dataset.n_actions", lambda v: v is None or v >= 2, "an integer >= 2 (or null)"),
    ("dataset.epsilon", lambda v: v is None or 0 <= v <= 1, "a number in [0, 1]"),
    ("dataset.random_part", lambda v: v is None or 0 <= v < 1, "a number in [0, 1)"),
    ("tracking.experiment", lambda v: bool(v), "a non-empty name"),
    ("tracking.claim_settle_s", lambda v: v >= 0, "a number >= 0"),
    ("fqi.target_every", lambda v: v >= 1, "an integer >= 1"),
    ("fqi.cql_alpha", lambda v: v >= 0, "a number >= 0"),
    ("targets.window", lambda v: v >= 1, "an integer >= 1"),
    ("targets.decay", lambda v: 0 <= v < 1, "a number in [0, 1)"),
    ("policy.patience", lambda v: v >= 1, "an integer >= 1"),
    ("policy.acting_states", lambda v: v is None or v >= 1, "an integer >= 1 (or null: none)"),
    ("eval.select_horizon", lambda v: v is None or v >= 1, "an integer >= 1 (or null)"),
    ("eval.probe_every", lambda v: v is None or v >= 0, "an integer >= 0 (0: no probe; or null)"),
    ("eval.survival_every", lambda v: v is None or v >= 1, "an integer >= 1 (or null)"),
    ("eval.survival_starts", lambda v: v is None or v >= 1, "an integer >= 1 (or null: all)"),
    ("dynamics.weight_decay", lambda v: v is None or v >= 0, "a number >= 0 (or null: 0)"),
    ("dynamics.elites", lambda v: v is None or v >= 1, "an integer >= 1 (or null: all)"),
    (
        "dynamics.loss",
        lambda v: v is None or v in choices.MODEL_LOSSES,
        f"one of {list(choices.MODEL_LOSSES)} (or null: mse)",
    ),
    ("eval.select_gamma", lambda v: v is None or 0 < v <= 1, "a number in (0, 1] (or null)"),
]
# The fqi remedies with the values that make them plain fqi: any other value needs mode=fqi.
FQI_PLAIN = {
    "double": False,
    "clip": False,
    "target_every": 1,
    "cql_alpha": 0.0,
    "running_max": False,
}


def _unknown_keys(node: dict, schema: dict, prefix: str = "") -> list[str]:
    """Keys of ``node`` that the schema does not have (Hydra's ``+key=value`` can add them)."""
    out = []
    for key, value in node.items():
        if key not in schema:
            out.append(f"{prefix}{key} (known here: {', '.join(schema)})")
        elif isinstance(value, dict) and isinstance(schema[key], dict):
            out += _unknown_keys(value, schema[key], f"{prefix}{key}.")
    return out


def validate(cfg: DictConfig) -> None:
    """Raise :class:`ConfigError` naming every key whose value is outside its allowed range."""
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"invalid configuration: no value for {missing} (set them in conf/)")
    schema = OmegaConf.to_container(OmegaConf.structured(QmaxConfig))
    unknown = _unknown_keys(OmegaConf.to_container(cfg), schema)
    if unknown:
        raise ConfigError("invalid configuration: unknown keys\n  " + "\n  ".join(unknown))
    problems = []
    mode = OmegaConf.select(cfg, "mode")
    if mode not in choices.MODES:  # read here, so that a mode added to choices.MODES is known
        problems.append(f"mode={mode!r} is invalid: must be one of {list(choices.MODES)}")
    source = OmegaConf.select(cfg, "dataset.name")
    if source not in choices.DATASETS:  # likewise: a source added to choices.DATASETS is known
        problems.append(
            f"dataset.name={source!r} is invalid: must be one of {list(choices.DATASETS)}"
        )
    for key, ok, allowed in _RULES:
        value = OmegaConf.select(cfg, key)
        if not ok(value):
            problems.append(f"{key}={value!r} is invalid: must be {allowed}")
    if OmegaConf.select(cfg, "mode") != "fqi":
        for key, plain in FQI_PLAIN.items():
            value = OmegaConf.select(cfg, f"fqi.{key}")
            if value != plain:
                problems.append(
                    f"fqi.{key}={value!r} is invalid with mode={OmegaConf.select(cfg, 'mode')}: "
                    f"the fqi remedies apply to mode=fqi only (plain: {plain!r})"
                )
    if (
        OmegaConf.select(cfg, "network.normalize")
        and (OmegaConf.select(cfg, "fqi.cql_alpha") or 0) > 0
        and OmegaConf.select(cfg, "network.head") == ACTION_INPUT
    ):
        problems.append(
            "network.normalize=true is invalid with fqi.cql_alpha > 0 and "
            "network.head=action_input: the CQL term is computed on raw action inputs (not "
            "supported yet; network.head=per_action has no action input)"
        )
    if (OmegaConf.select(cfg, "network.average") or 1) > 1 and len(
        OmegaConf.select(cfg, "network.hidden") or []
    ) != 1:
        problems.append("network.average > 1 is invalid with more than one hidden layer")
    if (OmegaConf.select(cfg, "network.average") or 1) > 1 and OmegaConf.select(
        cfg, "mode"
    ) == "fqi":
        problems.append(
            "network.average > 1 is invalid with mode=fqi: it averages the policy of the rollout "
            "modes (baseline, max); the fqi remedies are the fqi node's"
        )
    problems += _policy_problems(cfg)
    problems += _data_problems(cfg)
    if OmegaConf.select(cfg, "dynamics.name") != "learned" and OmegaConf.select(
        cfg, "dynamics.angles"
    ) not in (None, "raw"):
        problems.append(
            "dynamics.angles=sincos is invalid with dynamics=equations: it is how a learned "
            "model takes the periodic state variables (the equations wrap them themselves)"
        )
    elites, members = (
        OmegaConf.select(cfg, "dynamics.elites"),
        OmegaConf.select(cfg, "dynamics.members"),
    )
    if elites is not None and members is not None and elites > members:
        problems.append(
            f"dynamics.elites={elites} is invalid: more than dynamics.members={members}"
        )
    if OmegaConf.select(cfg, "dynamics.name") == "learned":
        for key, ok, allowed in _LEARNED_RULES:
            value = OmegaConf.select(cfg, key)
            if value is None or not ok(value):
                problems.append(f"{key}={value!r} is invalid: dynamics=learned needs {allowed}")
    if problems:
        raise ConfigError("invalid configuration:\n  " + "\n  ".join(problems))


def _policy_problems(cfg: DictConfig) -> list[str]:
    """The max-mode target rules and the distilled policy: where they apply."""
    sel = lambda key: OmegaConf.select(cfg, key)  # noqa: E731
    problems = []
    for key, what in (
        ("data_returns", "the logged returns"),
        ("cloned_policy", "its rollouts"),
        ("random_rollouts", "their values"),
    ):
        if sel(f"targets.{key}") and (sel("mode") != "max" or sel("targets.max") != "pointwise"):
            problems.append(
                f"targets.{key}=true is invalid with mode={sel('mode')} "
                f"targets.max={sel('targets.max')}: {what} join max mode's point-wise "
                "running max (mode=max targets.max=pointwise)"
            )
    rule = sel("targets.max")
    if rule != "pointwise" and sel("mode") != "max":
        problems.append(
            f"targets.max={rule} is invalid with mode={sel('mode')}: the rules combine max mode's "
            "rollout values (plain: pointwise)"
        )
    if sel("policy.distill"):
        if sel("targets.actions") != "all":
            problems.append(
                "policy.distill=true is invalid with targets.actions="
                f"{sel('targets.actions')}: the classifier learns argmax_a y(s, a), which needs "
                "a target for every action (targets.actions=all)"
            )
        if sel("mode") == "fqi":
            problems.append(
                "policy.distill=true is invalid with mode=fqi: it is the acting policy of the "
                "rollout modes (baseline, max); fqi bootstraps from Q itself"
            )
    if sel("policy.acting_states") and not sel("policy.distill"):
        problems.append(
            "policy.acting_states is invalid without policy.distill=true: the states join the "
            "distilled policy's fit"
        )
    if sel("policy.actor"):
        from qmax.envs import GRIDDED

        if not sel("policy.distill"):
            problems.append(
                "policy.actor=true needs policy.distill=true: the actor is the distilled policy, "
                "regressed onto argmax_a y(s, a)"
            )
        if sel("env.name") not in GRIDDED:
            problems.append(
                f"policy.actor=true is invalid with env={sel('env.name')}: an actor emits a "
                f"continuous action (env one of {sorted(GRIDDED)})"
            )
        if (sel("network.average") or 1) > 1:
            problems.append(
                "policy.actor=true is invalid with network.average > 1: the mean of actors is "
                "not an actor of the same shape"
            )
    return problems


COLLECTED = ("random_policy", "controller")  # the dataset sources that collect from the env


def _learned_only_problems(cfg: DictConfig, env: str, why: str) -> list[str]:
    """What an environment without equations (``env``, for the reason ``why``) refuses: another
    model than ``dynamics=learned``, and with it a known reward or termination."""
    sel = lambda key: OmegaConf.select(cfg, key)  # noqa: E731
    if sel("dynamics.name") != "learned":
        return [f"dynamics={sel('dynamics.name')} is invalid with env={env}: {why} "
                "(use dynamics=learned)"]  # fmt: skip
    return [
        f"dynamics.{key}=known is invalid with env={env}: {why} (use dynamics.{key}=learned)"
        for key in ("reward", "termination")
        if sel(f"dynamics.{key}") == "known"
    ]


def _data_problems(cfg: DictConfig) -> list[str]:
    """What a dataset source needs, and what a run without equations (env=none) or without a
    simulator (eval=none) must give up."""
    sel = lambda key: OmegaConf.select(cfg, key)  # noqa: E731
    source = sel("dataset.name")
    problems = []
    if source in COLLECTED:
        if sel("dataset.size") is None:
            problems.append(f"dataset.size=None is invalid: dataset={source} collects a number")
        if sel("dataset.seed") is None or sel("dataset.seed") < 0:
            problems.append(
                f"dataset.seed={sel('dataset.seed')!r} is invalid: must be an integer >= 0"
            )
        if sel("env.name") == NO_ENV:
            problems.append(
                f"env=none is invalid with dataset={source}: collecting data needs an "
                "environment (use dataset=file or dataset=minari)"
            )
    if source == "controller":
        if not sel("dataset.controller"):
            problems.append(
                "dataset.controller is missing: dataset=controller needs "
                "dataset.controller=builtin:NAME or a TorchScript file (src/export.py)"
            )
        for key in ("epsilon", "random_part"):
            if sel(f"dataset.{key}") is None:
                problems.append(f"dataset.{key}=None is invalid: dataset=controller needs it")
    else:
        for key in ("controller", "epsilon", "random_part"):
            if sel(f"dataset.{key}") is not None:
                problems.append(
                    f"dataset.{key}={sel(f'dataset.{key}')!r} is invalid with dataset={source}: "
                    "only dataset=controller runs a controller"
                )
    if source == "file" and not sel("dataset.path"):
        problems.append("dataset.path is missing: dataset=file needs dataset.path=FILE.npz")
    if source == "minari" and not sel("dataset.id"):
        problems.append("dataset.id is missing: dataset=minari needs dataset.id=NAMESPACE/NAME")
    if (
        source not in COLLECTED
        and sel("dataset.n_actions") is not None
        and sel("env.name") != NO_ENV
    ):
        problems.append(
            "dataset.n_actions is invalid with a named env: the env gives the action count"
        )
    if sel("env.name") == NO_ENV:
        why = "env=none has no equations"
        problems += _learned_only_problems(cfg, "none", why)
        if sel("eval.simulator"):
            problems.append(f"eval.simulator=true is invalid with env=none: {why} to simulate")
    if sel("env.name") in choices.OBSERVED_ENVS:
        name = sel("env.name")
        why = f"env={name} has no equations here (it is known only through Gymnasium)"
        problems += _learned_only_problems(cfg, name, why)
        if sel("eval.survival") is not False:  # null would log it with a learned model
            problems.append(
                f"eval.survival={sel('eval.survival')!r} is invalid with env={name}: its success "
                "is an episode's return in Gymnasium, which model_survival (a state criterion) "
                "cannot count (eval.survival=false)"
            )
    if sel("eval.simulator"):
        for key in ("episodes", "seed"):
            if sel(f"eval.{key}") is None:
                problems.append(f"eval.{key}=None is invalid: the simulator evaluation needs it")
    return problems


def params(plain_cfg: dict) -> dict[str, Any]:
    """The flattened config a run logs as params (and hashes into its run key): every key, but
    the :data:`ADDED_KEYS` that are unset."""
    return {k: v for k, v in flatten(plain_cfg).items() if not (v is None and k in ADDED_KEYS)}


def is_identity_key(key: str) -> bool:
    """Whether ``key`` (dotted) is part of what a run computes (see ``NON_IDENTITY_KEYS``)."""
    return not any(key == p or key.startswith(p + ".") for p in NON_IDENTITY_KEYS)


def run_name(overrides: list[str]) -> str:
    """A run's name from its command-line overrides: ``key=value`` items of the identity keys,
    sorted and joined by commas (Hydra's ``override_dirname`` format); ``defaults`` if none."""
    items = sorted(o for o in overrides if is_identity_key(o.split("=", 1)[0].lstrip("+~")))
    return ",".join(items) or "defaults"


def typed(cfg: DictConfig) -> QmaxConfig:
    """The validated config as one typed object (the schema's dataclasses, enums as StrEnum):
    what the runner passes down."""
    validate(cfg)
    return OmegaConf.to_object(cfg)


def as_plain(cfg: DictConfig) -> dict:
    """The resolved config as plain Python (enums as their names)."""
    return OmegaConf.to_container(cfg, resolve=True, enum_to_str=True)


def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}} -> {"a.b": 1}`` (lists stay values)."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out
