"""A hyperparameter search on the offline metric: Optuna over qmax's settings, no simulator.

Each trial is one qmax run (:func:`qmax.experiment.runner.run`, an MLflow run of its own, tagged
``search_study`` and ``search_trial``) of the base overrides plus the trial's values, and its
objective is computed from the store without the simulator:

    objective = max_i policy_value_select(pi_i)

the highest, over the run's iterations, of the undiscounted return (``eval.select_gamma=1``) of
``pi_i`` on the run's rollout model from the data's episode starts over ``eval.steps`` steps
(``eval.select_horizon``): one scale for every trial, whatever the searched rollout horizon or
discount (``policy_value`` itself is comparable only between runs of the same ``K`` and
``gamma``). ``--objective policy_value`` is allowed when neither is searched.

Resumable from Optuna's storage (an SQLite file by default): a finished trial is never run again,
and a trial that a kill left RUNNING is marked failed and its values are asked again first, so
that its qmax run, the same config, continues from its checkpoint (``resume=auto``). One search
process per study at a time (a second one would take the first's running trial for a stale one).

A search space is a list of ``KEY=SPEC`` items (:func:`parse_param`):
``float:LOW:HIGH[:log]``, ``int:LOW:HIGH[:STEP]``, ``choice:V1,V2,..`` (Hydra values, e.g.
``network.hidden=choice:[32],[64],[128]``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from qmax.choices import PROJECT_ROOT

log = logging.getLogger(__name__)

OBJECTIVES = ("policy_value_select", "policy_value")
SEARCHED_SCALE = ("rollout.horizon", "rollout.gamma")  # keys that change policy_value's scale
STUDY_TAG, TRIAL_TAG = "search_study", "search_trial"


class SearchError(ValueError):
    """A search that cannot run: the message names the item and the problem."""


@dataclass(frozen=True)
class Param:
    """One searched setting: a config key and its distribution."""

    key: str
    kind: str  # float | int | choice
    low: float = 0.0
    high: float = 0.0
    log: bool = False
    step: int = 1
    choices: tuple[str, ...] = ()

    def suggest(self, trial) -> str:
        """The trial's value as a Hydra override value."""
        if self.kind == "float":
            return repr(trial.suggest_float(self.key, self.low, self.high, log=self.log))
        if self.kind == "int":
            return str(trial.suggest_int(self.key, int(self.low), int(self.high), step=self.step))
        return trial.suggest_categorical(self.key, list(self.choices))


def parse_param(item: str) -> Param:
    """``KEY=float:LOW:HIGH[:log]``, ``KEY=int:LOW:HIGH[:STEP]`` or ``KEY=choice:V1,V2,..``;
    :class:`SearchError` naming the item otherwise."""
    key, sep, spec = item.partition("=")
    kind, _, rest = spec.partition(":")
    bad = f"search space item {item!r}"
    if not sep or not key or kind not in ("float", "int", "choice"):
        raise SearchError(
            f"{bad}: expected KEY=float:LOW:HIGH[:log], KEY=int:LOW:HIGH[:STEP] or "
            "KEY=choice:V1,V2,.."
        )
    if kind == "choice":
        values = tuple(v for v in _split_choices(rest) if v)
        if len(values) < 2:
            raise SearchError(f"{bad}: a choice needs at least two values")
        return Param(key, kind, choices=values)
    parts = rest.split(":")
    try:
        low, high = float(parts[0]), float(parts[1])
    except (IndexError, ValueError):
        raise SearchError(f"{bad}: LOW and HIGH must be numbers") from None
    if not low < high:
        raise SearchError(f"{bad}: LOW must be below HIGH")
    extra = parts[2:]
    if kind == "float":
        if extra not in ([], ["log"]):
            raise SearchError(f"{bad}: a float's only option is :log")
        if extra and low <= 0:
            raise SearchError(f"{bad}: a log scale needs LOW > 0")
        return Param(key, kind, low, high, log=bool(extra))
    if low != int(low) or high != int(high):
        raise SearchError(f"{bad}: an int's LOW and HIGH must be integers")
    step = int(extra[0]) if extra else 1
    return Param(key, kind, low, high, step=step)


def _split_choices(text: str) -> list[str]:
    """``[32],[64, 64],x`` -> ``['[32]', '[64, 64]', 'x']``: commas outside brackets."""
    out, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
        else:
            cur += ch
    out.append(cur.strip())
    return out


# qmax's own settings a user tunes first (the offline preset's), with ranges around the defaults
DEFAULT_SPACE = (
    "optimizer.lr=float:0.001:0.03:log",
    "network.hidden=choice:[32],[64],[128]",
    "fit.patience=int:10:100:10",
    "rollout.horizon=int:100:500:100",
    "network.average=int:1:5",
    "policy.patience=int:5:30:5",
)


def objective_value(client, run_id: str, metric: str) -> float:
    """The highest value of ``metric`` over a run's iterations (``-inf`` without one)."""
    values = [m.value for m in client.get_metric_history(run_id, metric) if math.isfinite(m.value)]
    return max(values) if values else -math.inf


@dataclass(frozen=True)
class SearchSettings:
    """A search, as the command line gave it."""

    study: str
    trials: int  # complete trials to reach
    space: tuple[Param, ...]
    base: tuple[str, ...]  # the qmax overrides every trial shares
    storage: str
    objective: str = "policy_value_select"
    seed: int = 0  # the sampler's (TPE) seed
    sweep_dir: str = ""

    def check(self) -> None:
        if self.trials < 1:
            raise SearchError(f"--trials {self.trials}: must be at least 1")
        if self.objective not in OBJECTIVES:
            raise SearchError(f"--objective {self.objective!r}: one of {OBJECTIVES}")
        keys = [p.key for p in self.space]
        if len(set(keys)) != len(keys):
            raise SearchError(f"a key is searched twice: {sorted(keys)}")
        fixed = {o.split("=", 1)[0] for o in self.base}
        if fixed & set(keys):
            raise SearchError(f"searched and fixed at once: {sorted(fixed & set(keys))}")
        if self.objective == "policy_value" and set(keys) & set(SEARCHED_SCALE):
            raise SearchError(
                "--objective policy_value compares runs of one rollout horizon and discount "
                f"only; with {sorted(set(keys) & set(SEARCHED_SCALE))} searched use "
                "policy_value_select (the same scale for every trial)"
            )


def trial_overrides(s: SearchSettings, values: dict[str, str], steps: int) -> list[str]:
    """The qmax overrides of a trial: the base, the searched values and, for the default
    objective, ``policy_value_select``'s fixed scale (``eval.select_horizon`` = ``eval.steps``,
    ``eval.select_gamma=1``, unless the base sets them); ``variant`` names the study."""
    out = [*s.base, *(f"{k}={v}" for k, v in values.items())]
    given = {o.split("=", 1)[0] for o in s.base}
    if s.objective == "policy_value_select":
        if "eval.select_horizon" not in given:
            out.append(f"eval.select_horizon={steps}")
        if "eval.select_gamma" not in given:
            out.append("eval.select_gamma=1.0")
    if "variant" not in given:
        out.append(f"variant=search-{s.study}")
    return out


def requeue_stale(study) -> list[int]:
    """Trials a kill interrupted (left RUNNING by SIGKILL, or failed with the user attribute
    ``interrupted`` by Ctrl-C or SIGTERM), each asked again once, first in line (its values
    enqueued, with ``requeued_from``), so that its qmax run continues; a RUNNING one is marked
    failed first. Returns their numbers."""
    import optuna

    states = optuna.trial.TrialState
    trials = study.get_trials(deepcopy=False)
    requeued = {t.user_attrs.get("requeued_from") for t in trials}
    stale = [
        t for t in trials
        if (t.state == states.RUNNING or (t.state == states.FAIL and t.user_attrs.get("interrupted")))
        and t.number not in requeued
    ]  # fmt: skip
    for t in stale:
        if t.state == states.RUNNING:  # its process is gone: fail it
            study.tell(t.number, state=states.FAIL)
        study.enqueue_trial(t.params, user_attrs={"requeued_from": t.number}, skip_if_exists=False)
    return [t.number for t in stale]


def run_search(
    s: SearchSettings,
    run_trial: Callable[[list[str], int], str],
    objective_of: Callable[[str], float],
    steps: int,
    *,
    say: Callable[[str], None] = log.info,
):
    """Ask Optuna (TPE, seed ``s.seed`` plus the trials so far) for trials until ``s.trials``
    are complete; each runs
    ``run_trial(overrides, number) -> MLflow run id`` and scores ``objective_of(run_id)``.
    Returns the study."""
    import optuna

    s.check()
    study = optuna.create_study(
        study_name=s.study, storage=open_storage(s.storage), direction="maximize",
        load_if_exists=True,
    )  # fmt: skip
    # the sampler's stream continues where the study stands (seeded with the trials so far), so
    # that a continued search asks new values, not its first ones again
    study.sampler = optuna.samplers.TPESampler(seed=s.seed + len(study.get_trials(deepcopy=False)))
    requeued = requeue_stale(study)
    if requeued:
        say(f"search {s.study}: trial(s) {requeued} were interrupted: asked again first")

    def objective(trial) -> float:
        values = {p.key: p.suggest(trial) for p in s.space}
        try:
            run_id = run_trial(trial_overrides(s, values, steps), trial.number)
        except KeyboardInterrupt:  # Ctrl-C or SIGTERM: this trial is asked again on resume
            trial.set_user_attr("interrupted", True)
            raise
        trial.set_user_attr("run_id", run_id)
        value = objective_of(run_id)
        say(
            f"search {s.study}: trial {trial.number} {values}: {s.objective} {value:.4f} (run {run_id})"
        )
        return value

    def complete() -> int:
        done = optuna.trial.TrialState.COMPLETE
        return sum(t.state == done for t in study.get_trials(deepcopy=False))

    while complete() < s.trials:
        study.optimize(objective, n_trials=1, catch=())
    return study


def default_storage() -> str:
    return f"sqlite:///{Path(PROJECT_ROOT) / 'optuna.db'}"


JOURNAL = "journal:"  # a storage URL's prefix: Optuna's journal, a text file of its operations


def open_storage(url: str):
    """The Optuna storage of a ``--storage`` value: ``journal:PATH`` is Optuna's journal storage,
    an append-only text file (one JSON line per operation) that can be committed beside a
    study's report and continued on another machine; anything else an RDB URL
    (``sqlite:///optuna.db``), passed to Optuna as it is."""
    if not url.startswith(JOURNAL):
        return url
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend

    path = Path(url[len(JOURNAL) :])
    if not path.name:
        raise SearchError(f"--storage {url!r}: a journal needs a file path after {JOURNAL!r}")
    if not path.parent.is_dir():
        raise SearchError(f"--storage {url!r}: the folder {str(path.parent)!r} does not exist")
    return JournalStorage(JournalFileBackend(str(path)))


def copy_study(study: str, from_url: str, to_url: str) -> int:
    """Copy ``study`` (its trials, values and attributes) from one storage to another, e.g. from
    a machine's SQLite file into a journal to commit; refused if the target already holds a
    study of that name. Returns the number of trials copied."""
    import optuna

    for prefix in ("sqlite:///", JOURNAL):  # a file storage that is not there: not created empty
        if from_url.startswith(prefix) and not Path(from_url[len(prefix) :]).is_file():
            raise SearchError(f"no storage at {from_url}: nothing to copy")
    source, target = open_storage(from_url), open_storage(to_url)
    names = {s.study_name for s in optuna.get_all_study_summaries(source)}
    if study not in names:
        raise SearchError(f"no study {study!r} in {from_url} (it holds {sorted(names)})")
    if study in {s.study_name for s in optuna.get_all_study_summaries(target)}:
        raise SearchError(f"{to_url} already holds a study {study!r}: not overwritten")
    optuna.copy_study(from_study_name=study, from_storage=source, to_storage=target)
    return len(optuna.load_study(study_name=study, storage=target).trials)


def summary_lines(study, objective: str) -> list[str]:
    """The trials in a table (number, state, objective, values, run) and the best one."""
    import optuna

    lines = [f"| trial | state | {objective} | values | run |", "|---|---|---|---|---|"]
    for t in study.get_trials(deepcopy=False):
        value = "" if t.value is None else f"{t.value:.4f}"
        params = ", ".join(f"{k}={v}" for k, v in t.params.items())
        lines.append(
            f"| {t.number} | {t.state.name} | {value} | {params} | {t.user_attrs.get('run_id', '')} |"
        )
    done = [
        t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE
    ]
    if done:
        b = study.best_trial
        lines += [
            "",
            f"best: trial {b.number}, {objective} {b.value:.4f}, {b.params}, run {b.user_attrs.get('run_id')}",
        ]
    return lines
