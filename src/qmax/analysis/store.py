"""Reading the MLflow store: the runs of a sweep (tag filters, the settings check), their metric
histories as one table (one row per run and iteration) and Figure 1's probe artifacts.

Reading never creates a store and never selects an analysis run (tag ``qmax.analysis=true``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from qmax import glossary
from qmax.analysis.errors import (
    AnalysisError,
    MissingArtifactError,
    MissingMetricError,
    MixedSettingsError,
    NoRunsError,
    StoreError,
)
from qmax.analysis.stats import (
    _iter_series,
    _mode_rank,
    _seed_list,
    _sort_key_value,
    probe_iterations,
)
from qmax.choices import PEER_TAG, PROJECT_ROOT
from qmax.experiment.config import NON_IDENTITY_KEYS
from qmax.experiment.tracking import also_sweep_tag

ANALYSIS_TAG = "qmax.analysis"  # tag of the analysis runs: never part of a sweep's data
# Metrics every analysed run must have: the figures and tables are built from these (a run
# without a simulator, eval=none, has no success_rate: its column is NaN, see `simulated`).
REQUIRED_METRICS = ("target_mean", "policy_value", "fit_val_mse", "success_rate")
SIMULATOR_METRICS = ("success_rate",)
# Column order of the per-iteration table: the glossary's (other metrics follow alphabetically).
METRIC_ORDER = glossary.ORDER
# Params allowed to differ between the runs of one analysis (what a sweep varies, where results go).
IGNORED_PARAMS = ("seed", "mode", "threads", *NON_IDENTITY_KEYS)
RUN_COLUMNS = ("run_id", "run_name", "mode", "seed", "dynamics")
# Figure 1's probe of the runs whose probe/grid.npz predates the probed variable's name and the
# action names (cart-pole: the pole angle, two actions).
PROBE_FALLBACK_VARIABLE = "theta"
PROBE_FALLBACK_LABEL = "pole angle theta (rad)"
PROBE_FALLBACK_ACTION_NAMES = ("push left", "push right")


def default_uri(project_root: Path = PROJECT_ROOT) -> str:
    """``$MLFLOW_TRACKING_URI`` if set, else the project's embedded SQLite store (the same
    resolution as the training runs')."""
    from qmax.experiment.tracking import resolve_uri

    return resolve_uri(None, project_root)


def open_store(uri: str):
    """An ``MlflowClient`` on an existing store, or :class:`StoreError`.

    Reading never creates a store: a SQLite URI must name an existing file (MLflow would
    otherwise create an empty database), a file store an existing folder, and a server must
    answer.
    """
    from mlflow.tracking import MlflowClient

    from qmax.experiment.tracking import fail_fast_http

    if uri.startswith("sqlite:"):
        from sqlalchemy.engine import make_url

        try:
            database = make_url(uri).database
        except Exception as err:
            raise StoreError(f"tracking URI {uri!r} is not a valid SQLite URI: {err}") from err
        if not database or database == ":memory:":
            raise StoreError(f"tracking URI {uri!r} names no database file")
        path = Path(database)
        if not path.is_file():
            raise StoreError(
                f"tracking store {uri!r}: no database file at {path.resolve()} (the analysis "
                "never creates a store; pass --tracking-uri sqlite:////ABS/PATH/mlflow.db or set "
                "MLFLOW_TRACKING_URI)"
            )
    elif uri.startswith("file:") or "://" not in uri:
        path = Path(uri.removeprefix("file://").removeprefix("file:"))
        if not path.is_dir():
            raise StoreError(f"tracking store {uri!r}: folder {path} does not exist")
    client = MlflowClient(tracking_uri=uri)
    try:
        with fail_fast_http():
            client.search_experiments(max_results=1)
    except Exception as err:
        raise StoreError(
            f"cannot read tracking store {uri!r}: {type(err).__name__}: {err}"
        ) from err
    return client


def experiment_id(client, name: str, uri: str = "") -> str:
    """The id of the active experiment ``name``, or :class:`NoRunsError` listing the others."""
    exp = client.get_experiment_by_name(name)
    if exp is None or exp.lifecycle_stage != "active":
        names = sorted(e.name for e in client.search_experiments())
        raise NoRunsError(
            f"no active MLflow experiment {name!r} in {uri or 'the store'}; "
            f"experiments there: {names or 'none'} (pass --experiment)"
        )
    return exp.experiment_id


def _all_runs(client, experiment_ids: list[str], filter_string: str = "", order_by=None) -> list:
    runs, token = [], None
    while True:
        page = client.search_runs(
            experiment_ids, filter_string, max_results=1000, order_by=order_by, page_token=token
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def is_analysis(run) -> bool:
    return run.data.tags.get(ANALYSIS_TAG, "").lower() == "true"


def is_peer(run) -> bool:
    """Whether ``run`` is a peer's (another library's algorithm, :mod:`qmax.interop.peers`): never part
    of a sweep's data; :func:`peer_runs` lists them beside it."""
    return bool(run.data.tags.get(PEER_TAG))


def list_sweeps(client, exp_id: str) -> pd.DataFrame:
    """The sweeps of an experiment: ``sweep, runs, finished, last_start`` (newest first)."""
    rows = [
        {
            "sweep": r.data.tags.get("sweep", ""),
            "finished": r.info.status == "FINISHED",
            "start": r.info.start_time or 0,
        }
        for r in _all_runs(client, [exp_id])
        if not is_analysis(r) and not is_peer(r)
    ]
    if not rows:
        return pd.DataFrame(columns=["sweep", "runs", "finished", "last_start"])
    df = pd.DataFrame(rows)
    out = df.groupby("sweep").agg(
        runs=("sweep", "size"), finished=("finished", "sum"), last_start=("start", "max")
    )
    out["last_start"] = pd.to_datetime(out["last_start"], unit="ms")
    return out.sort_values("last_start", ascending=False).reset_index()


def latest_sweep(client, exp_id: str) -> str | None:
    """The ``sweep`` tag of the most recently started run that is not an analysis run."""
    token = None
    while True:
        page = client.search_runs(
            [exp_id], "", max_results=200, order_by=["attributes.start_time DESC"], page_token=token
        )
        for r in page:
            if not is_analysis(r) and not is_peer(r) and r.data.tags.get("sweep"):
                return r.data.tags["sweep"]
        token = page.token
        if not token:
            return None


def _quote(value: str) -> str | None:
    """``value`` as an MLflow filter-string literal, or None when it cannot be quoted."""
    if "'" not in value:
        return f"'{value}'"
    if '"' not in value:
        return f'"{value}"'
    return None


def _describe_sweeps(sweeps: pd.DataFrame, limit: int = 10) -> str:
    if sweeps.empty:
        return "the experiment has no runs"
    lines = [
        f"  {s.sweep or '<no sweep tag>'}  ({s.runs} runs, {s.finished} finished, last started "
        f"{s.last_start:%Y-%m-%d %H:%M:%S})"
        for s in sweeps.head(limit).itertuples()
    ]
    more = f"\n  ... and {len(sweeps) - limit} more" if len(sweeps) > limit else ""
    return "available sweeps (newest first):\n" + "\n".join(lines) + more


def parse_filters(items: Iterable[str]) -> dict[str, list[str]]:
    """``["mode=max", "params.rollout.horizon=30"]`` -> ``{"mode": ["max"], ...}``.

    A plain key is a run tag; ``params.KEY`` is a run param; a key given twice matches either
    value.
    """
    out: dict[str, list[str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise AnalysisError(f"filter {item!r} is not KEY=VALUE (e.g. dynamics=equations)")
        out.setdefault(key.strip(), []).append(value.strip())
    return out


def _matches(run, filters: Mapping[str, Sequence[str]]) -> bool:
    for key, values in filters.items():
        if key.startswith("params."):
            got = run.data.params.get(key.removeprefix("params."))
        else:
            got = run.data.tags.get(key.removeprefix("tags."))
        if got not in values:
            return False
    return True


def _ignored(key: str) -> bool:
    return any(key == p or key.startswith(p + ".") for p in IGNORED_PARAMS)


def check_settings(runs: Sequence, group_by: Sequence[str] = ()) -> dict[str, str]:
    """Refuse runs that differ in a setting other than seed, mode and where-results-go keys.

    Returns the settings shared by all runs (param -> value). Keys in ``group_by`` may differ
    (they become extra columns), and so may keys that the groups determine: a key with one value
    within every group of the ``group_by`` keys (``--group-by variant``: the settings that make
    each variant what it is). Any other differing key raises :class:`MixedSettingsError` naming
    the key, its values and which runs have them.
    """
    keys = sorted({k for r in runs for k in r.data.params})
    unknown = [k for k in group_by if k not in keys]
    if unknown:
        raise AnalysisError(
            f"--group-by {unknown}: no selected run has such a param; params are: {keys}"
        )
    shared, problems, differing = {}, [], []
    for key in keys:
        if _ignored(key) or key in group_by:
            continue
        by_value: dict[str, list[str]] = {}
        for r in runs:
            by_value.setdefault(r.data.params.get(key, "<missing>"), []).append(
                r.info.run_name or r.info.run_id
            )
        if len(by_value) == 1:
            shared[key] = next(iter(by_value))
            continue
        if group_by and _determined_by_groups(runs, key, group_by):
            continue
        described = "".join(
            f"\n    {value!r}: {len(names)} run(s): {', '.join(names[:3])}"
            + (", ..." if len(names) > 3 else "")
            for value, names in sorted(by_value.items(), key=lambda kv: _sort_key_value(kv[0]))
        )
        problems.append(f"  {key}:{described}")
        differing.append(key)
    if problems:
        raise MixedSettingsError(
            "the selected runs differ in settings other than seed and mode:\n"
            + "\n".join(problems)
            + f"\nPass --group-by {' '.join(differing)} to compare them as groups, or narrow the "
            "selection (--sweep, --mode, --dynamics, --filter KEY=VALUE, "
            "--filter params.KEY=VALUE)."
        )
    return shared


def _determined_by_groups(runs: Sequence, key: str, group_by: Sequence[str]) -> bool:
    """Whether ``key`` has one value within each group of runs with equal ``group_by`` params."""
    seen: dict[tuple, str] = {}
    for r in runs:
        group = tuple(r.data.params.get(k, "<missing>") for k in group_by)
        value = r.data.params.get(key, "<missing>")
        if seen.setdefault(group, value) != value:
            return False
    return True


@dataclass(frozen=True)
class Selection:
    """The runs one analysis covers and how they were found."""

    uri: str
    experiment: str
    experiment_id: str
    sweep: str
    filters: dict[str, list[str]]
    group_by: tuple[str, ...]
    runs: tuple  # mlflow.entities.Run, sorted by group, mode, seed
    shared_params: dict[str, str] = field(default_factory=dict)
    include_unfinished: bool = False


def _seed(run) -> int | str:
    s = run.data.tags.get("seed", run.data.params.get("seed", ""))
    try:
        return int(s)
    except ValueError:
        return s


def select_runs(
    client,
    uri: str,
    experiment: str,
    sweep: str | Sequence[str] | None = None,
    *,
    filters: Mapping[str, Sequence[str]] | None = None,
    group_by: Sequence[str] = (),
    include_unfinished: bool = False,
) -> Selection:
    """The runs of ``sweep`` (default: the newest; several sweeps: their union) matching
    ``filters``, checked for mixed settings.

    Analysis runs are never selected. Only FINISHED runs unless ``include_unfinished``.
    """
    filters = {k: list(v) for k, v in (filters or {}).items()}
    exp_id = experiment_id(client, experiment, uri)
    if sweep is None:
        sweep = latest_sweep(client, exp_id)
        if sweep is None:
            raise NoRunsError(f"experiment {experiment!r} in {uri} has no runs with a sweep tag")
    sweeps = [sweep] if isinstance(sweep, str) else list(sweep)
    sweep = " + ".join(sweeps)
    quoted = _quote(sweeps[0]) if len(sweeps) == 1 else ""
    candidates = _all_runs(
        client, [exp_id], f"tags.sweep = {quoted}" if quoted else "", ["attributes.start_time ASC"]
    )
    # runs a relaunch of the sweep skipped (FINISHED before it) carry the tag also_sweep_<hash>
    seen = {r.info.run_id for r in candidates}
    for name in sweeps:
        key = also_sweep_tag(name)
        for r in _all_runs(client, [exp_id], f"tags.{key} != ''", ["attributes.start_time ASC"]):
            if r.info.run_id not in seen and r.data.tags.get(key) == name:
                candidates.append(r)
                seen.add(r.info.run_id)

    def member(r, name: str) -> bool:
        """Whether run ``r`` belongs to the sweep ``name`` (its own, or one that skipped it)."""
        tags = r.data.tags
        return tags.get("sweep") == name or tags.get(also_sweep_tag(name)) == name

    in_sweep = [
        r
        for r in candidates
        if any(member(r, name) for name in sweeps) and not is_analysis(r) and not is_peer(r)
    ]
    # several sweeps: each must hold runs (a mistyped one would drop out of the union unnoticed)
    empty = (
        [n for n in sweeps if not any(member(r, n) for r in in_sweep)] if len(sweeps) > 1 else []
    )
    if empty:
        raise NoRunsError(
            f"no runs in sweep {', '.join(map(repr, empty))} (experiment {experiment!r} in "
            f"{uri}), one of the {len(sweeps)} sweeps asked for.\n"
            + _describe_sweeps(list_sweeps(client, exp_id))
        )
    matching = [r for r in in_sweep if _matches(r, filters)]
    runs = [r for r in matching if include_unfinished or r.info.status == "FINISHED"]
    if not runs:
        searched = f"experiment {experiment!r} in {uri}, sweep {sweep!r}"
        if filters:
            searched += f", filters {filters}"
        statuses = pd.Series([r.info.status for r in in_sweep]).value_counts().to_dict()
        if not in_sweep:
            found = _describe_sweeps(list_sweeps(client, exp_id))
        elif not matching:
            found = (
                f"the sweep has {len(in_sweep)} run(s) (status: {statuses}) but none matches "
                "the filters"
            )
        else:
            found = (
                f"the sweep has {len(matching)} matching run(s) but none is FINISHED (status: "
                f"{statuses}); pass --include-unfinished to analyse them anyway"
            )
        raise NoRunsError(f"no runs to analyse: searched {searched}.\n{found}")
    group_by = tuple(group_by)
    shared = check_settings(runs, group_by)
    runs.sort(
        key=lambda r: (
            tuple(_sort_key_value(r.data.params.get(k, "")) for k in group_by),
            _mode_rank(r.data.tags.get("mode", "")),
            r.data.tags.get("mode", ""),
            _sort_key_value(str(_seed(r))),
            r.info.start_time or 0,
        )
    )
    return Selection(
        uri=uri,
        experiment=experiment,
        experiment_id=exp_id,
        sweep=sweep,
        filters=filters,
        group_by=group_by,
        runs=tuple(runs),
        shared_params=shared,
        include_unfinished=include_unfinished,
    )


def _metric_order(names: Iterable[str]) -> list[str]:
    names = set(names)
    return [m for m in METRIC_ORDER if m in names] + sorted(names - set(METRIC_ORDER))


def simulated(run) -> bool:
    """Whether the run evaluated its policies on a simulator (not ``eval=none``; runs from before
    the option always did)."""
    return run.data.params.get("eval.simulator", "True") != "False"


def _offline(metrics: Sequence[str]) -> tuple[str, ...]:
    return tuple(m for m in metrics if m not in SIMULATOR_METRICS)


def iteration_table(client, selection: Selection) -> pd.DataFrame:
    """One row per run and iteration: ``run_id, run_name, mode, seed, dynamics, <group-by
    params>, iteration`` and one column per metric (NaN where a run did not log it at that step,
    e.g. ``greedy_changed`` at iteration 0). A repeated step keeps the latest value.

    Raises :class:`MissingMetricError` when a run lacks one of :data:`REQUIRED_METRICS`.
    """
    rows = []
    names: set[str] = set()
    for run in selection.runs:
        rid, rname = run.info.run_id, run.info.run_name or run.info.run_id
        required = REQUIRED_METRICS if simulated(run) else _offline(REQUIRED_METRICS)
        missing = [m for m in required if m not in run.data.metrics]
        if missing:
            raise MissingMetricError(
                f"run {rname!r} ({rid}, status {run.info.status}) has no metric "
                f"{', '.join(missing)} (it has: {sorted(run.data.metrics) or 'none'}); the "
                "analysis needs " + ", ".join(required) + ". Exclude the run with "
                "--filter, or rerun it."
            )
        base = {
            "run_id": rid,
            "run_name": rname,
            "mode": run.data.tags.get("mode", run.data.params.get("mode", "")),
            "seed": _seed(run),
            "dynamics": run.data.tags.get("dynamics", run.data.params.get("dynamics.name", "")),
        }
        base.update({k: run.data.params.get(k, "") for k in selection.group_by})
        per_step: dict[int, dict[str, float]] = {}
        for name in run.data.metrics:
            names.add(name)
            history = sorted(
                client.get_metric_history(rid, name), key=lambda m: (m.step, m.timestamp)
            )
            for m in history:
                per_step.setdefault(int(m.step), {})[name] = float(m.value)
        rows.extend({**base, "iteration": step, **values} for step, values in per_step.items())
    names |= set(SIMULATOR_METRICS)  # a NaN column where no run had a simulator
    columns = [*RUN_COLUMNS, *selection.group_by, "iteration", *_metric_order(names)]
    table = pd.DataFrame(rows, columns=columns)
    order = {r.info.run_id: j for j, r in enumerate(selection.runs)}
    table = table.sort_values(
        ["run_id", "iteration"], key=lambda c: c.map(order) if c.name == "run_id" else c
    )
    return table.reset_index(drop=True)


def load_runs(
    tracking_uri: str | None = None,
    experiment: str = "qmax-cartpole",
    sweep: str | None = None,
    *,
    filters: Mapping[str, Sequence[str]] | None = None,
    group_by: Sequence[str] = (),
    include_unfinished: bool = False,
) -> pd.DataFrame:
    """The per-iteration table of a sweep, straight from the store (see :func:`iteration_table`).

    ``df.attrs`` holds ``tracking_uri``, ``experiment``, ``sweep`` and ``group_by``.
    """
    uri = tracking_uri or default_uri()
    client = open_store(uri)
    sel = select_runs(
        client,
        uri,
        experiment,
        sweep,
        filters=filters,
        group_by=group_by,
        include_unfinished=include_unfinished,
    )
    table = iteration_table(client, sel)
    table.attrs.update(
        tracking_uri=uri, experiment=experiment, sweep=sel.sweep, group_by=list(sel.group_by)
    )
    return table


@dataclass(frozen=True)
class ProbeGrid:
    """Figure 1's probe as a run logged it in ``probe/grid.npz``: one state variable swept over
    ``values`` (the other state variables fixed), every action in ``actions`` taken from each
    probe state."""

    values: np.ndarray  # (P,) the swept state variable's values
    variable: str = PROBE_FALLBACK_VARIABLE  # its name, e.g. "theta"
    label: str = PROBE_FALLBACK_LABEL  # its axis label, e.g. "pole angle theta (rad)"
    actions: tuple[int, ...] = (0, 1)  # row j of a targets array belongs to action actions[j]
    action_names: tuple[str, ...] = PROBE_FALLBACK_ACTION_NAMES  # one per action, "" if unnamed

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], source: str = "probe/grid.npz"):
        """The grid from the arrays of ``probe/grid.npz``.

        Keys: ``values`` (P,), ``variable`` and ``label`` (0-d strings), ``actions`` (A,),
        ``action_names`` (A,). Older runs logged only ``theta`` (P,) and ``actions``; their
        variable is ``theta`` with :data:`PROBE_FALLBACK_LABEL`, and a ``theta`` probe of two
        actions gets :data:`PROBE_FALLBACK_ACTION_NAMES` (other unnamed actions stay unnamed).
        """
        if "values" in arrays:
            values = arrays["values"]
        elif "theta" in arrays:
            values = arrays["theta"]
        else:
            raise MissingArtifactError(
                f"{source} has neither 'values' nor 'theta' (its arrays: {sorted(arrays)})"
            )
        variable = (
            str(arrays["variable"].item()) if "variable" in arrays else PROBE_FALLBACK_VARIABLE
        )
        if "label" in arrays:
            label = str(arrays["label"].item())
        else:
            label = PROBE_FALLBACK_LABEL if variable == PROBE_FALLBACK_VARIABLE else variable
        actions = tuple(int(a) for a in arrays["actions"]) if "actions" in arrays else (0, 1)
        if "action_names" in arrays:
            names = tuple(str(n) for n in arrays["action_names"])
        elif variable == PROBE_FALLBACK_VARIABLE and len(actions) == 2:
            names = PROBE_FALLBACK_ACTION_NAMES
        else:
            names = ("",) * len(actions)
        if len(names) != len(actions):
            raise AnalysisError(
                f"{source}: {len(actions)} actions {list(actions)} but {len(names)} action names "
                f"{list(names)}"
            )
        return cls(values, variable, label, actions, names)


@dataclass(frozen=True)
class ProbeRow:
    """One row of Figure 1: a series' run at the chosen seed and its probe targets."""

    label: str
    run_name: str
    grid: ProbeGrid  # the probe states and actions
    targets: dict[int, np.ndarray]  # iteration -> (A, P) targets, row j: action grid.actions[j]


def load_probe(
    client, run_id: str, iterations: Sequence[int]
) -> tuple[ProbeGrid, dict[int, np.ndarray]]:
    """The probe grid and ``{iteration: targets (A, P)}`` of one run, from its probe artifacts
    (see :meth:`ProbeGrid.from_arrays` for the grid's format, old and new)."""
    from mlflow.exceptions import MlflowException

    def fetch(path: str, tmp: str) -> dict[str, np.ndarray]:
        try:
            local = client.download_artifacts(run_id, path, tmp)
        except (MlflowException, OSError) as err:
            raise MissingArtifactError(
                f"run {run_id} has no artifact {path!r} (Figure 1 needs probe/grid.npz and "
                f"probe/probe_iter_NNN.npz; baseline runs log the probe only at the 4 iterations "
                f"Figure 1 draws by default unless run with eval.probe_all=true; a run with "
                f"eval.probe_every=k logs it at iterations 0, k, 2k, .. and the last, with 0 "
                f"never): {err}"
            ) from err
        with np.load(local) as npz:
            return {k: npz[k] for k in npz.files}

    with tempfile.TemporaryDirectory() as tmp:
        grid = ProbeGrid.from_arrays(fetch("probe/grid.npz", tmp), f"run {run_id}: probe/grid.npz")
        targets = {i: fetch(f"probe/probe_iter_{i:03d}.npz", tmp)["targets"] for i in iterations}
    shape = (len(grid.actions), len(grid.values))
    for i, y in targets.items():
        if y.shape != shape:
            raise AnalysisError(
                f"run {run_id}: probe/probe_iter_{i:03d}.npz has targets of shape {y.shape}, but "
                f"probe/grid.npz has {shape[0]} actions and {shape[1]} {grid.variable} values "
                f"(expected {shape})"
            )
    return grid, targets


def probe_rows(
    client,
    selection: Selection,
    table: pd.DataFrame,
    seed: int | str | None = None,
    iterations: Sequence[int] | None = None,
) -> tuple[int | str, list[ProbeRow]]:
    """Figure 1's data: per series, the run with ``seed`` (default: the smallest seed) and the
    probe targets at ``iterations`` (default: 4 evenly chosen iterations of that run)."""
    seeds = sorted(table["seed"].unique(), key=lambda s: _sort_key_value(str(s)))
    if seed is None:
        seed = seeds[0].item() if hasattr(seeds[0], "item") else seeds[0]
    elif str(seed) not in {str(s) for s in seeds}:
        raise AnalysisError(
            f"--seed {seed}: no selected run has it; seeds: {_seed_list(table['seed'])}"
        )
    rows = []
    for label, _, sub in _iter_series(table, selection.group_by):
        runs = sub[sub["seed"].astype(str) == str(seed)]
        if runs.empty:
            continue
        run_id = runs["run_id"].iloc[0]
        available = sorted(runs["iteration"].unique())
        if iterations:
            wanted = [int(i) for i in iterations]
            missing = sorted(set(wanted) - set(available))
            if missing:
                raise AnalysisError(
                    f"--iterations {missing}: not logged by run {runs['run_name'].iloc[0]!r} "
                    f"({label}, seed {seed}); it has iterations {available[0]}..{available[-1]}"
                )
        else:
            wanted = probe_iterations(available)
        grid, targets = load_probe(client, run_id, wanted)
        rows.append(ProbeRow(label, runs["run_name"].iloc[0], grid, targets))
    return seed, rows


# -- the peers ------------------------------------------------------------------------------------
# The params a peer must share with the analysed runs to be listed beside them: the data (every
# dataset.* and env.* param) and the evaluation (its start states, steps and simulator).
PEER_MATCH_PARAMS = ("eval.episodes", "eval.steps", "eval.seed", "eval.simulator")
PEER_MATCH_TAGS = ("env", "dataset", "dataset_sha256")
PEER_COLUMNS = ("run_id", "run_name", "mode", "seed", "algorithm", "n_steps")


def _peer_key(key: str) -> bool:
    return (key.startswith(("dataset.", "env.")) and not _ignored(key)) or key in PEER_MATCH_PARAMS


@dataclass(frozen=True)
class Peers:
    """The peer runs listed beside a selection, and how many peers of the experiment were not
    (other data or another evaluation)."""

    runs: tuple  # mlflow.entities.Run, sorted by mode and seed
    others: int = 0


def peer_runs(client, selection: Selection) -> Peers:
    """The peers (tag ``qmax.peer``) in the selection's experiment on the same data and with the
    same evaluation: each of their ``dataset.*``, ``env.*`` and ``eval.episodes/steps/seed/
    simulator`` params and their ``env``, ``dataset`` and ``dataset_sha256`` tags has a value
    that one of the selected runs has (with ``--group-by dataset.seed``, a peer joins the group
    of its own value). FINISHED only, unless the selection includes unfinished runs."""
    runs = selection.runs
    keys = {k for r in runs for k in r.data.params if _peer_key(k)}
    values = {k: {r.data.params.get(k, "<missing>") for r in runs} for k in keys}
    tag_values = {t: {r.data.tags.get(t, "<missing>") for r in runs} for t in PEER_MATCH_TAGS}
    matched, others = [], 0
    tagged = f"tags.`{PEER_TAG}` LIKE '%'"  # the store filters: the peers only
    for r in _all_runs(client, [selection.experiment_id], tagged, ["attributes.start_time ASC"]):
        if not is_peer(r) or not (selection.include_unfinished or r.info.status == "FINISHED"):
            continue
        own = keys | {k for k in r.data.params if _peer_key(k)}
        same_data = all(r.data.params.get(k, "<missing>") in values.get(k, set()) for k in own)
        same_tags = all(r.data.tags.get(t, "<missing>") in v for t, v in tag_values.items())
        if same_data and same_tags:
            matched.append(r)
        else:
            others += 1
    matched.sort(
        key=lambda r: (
            tuple(_sort_key_value(r.data.params.get(k, "")) for k in selection.group_by),
            r.data.tags.get("mode", ""),
            _sort_key_value(str(_seed(r))),
            r.info.start_time or 0,
        )
    )
    return Peers(tuple(matched), others)


def peer_table(client, peers: Peers, group_by: Sequence[str] = ()) -> pd.DataFrame:
    """One row per peer run and checkpoint: ``run_id, run_name, mode, seed, algorithm, n_steps,
    <group-by params>, step`` (gradient steps) and the metrics ``success_rate``,
    ``mean_episode_length``, ``time_train_s``, where the offline judge scored it
    (``src/peers.py judge``) ``policy_value`` and ``model_survival``, and where d3rlpy's FQE
    estimated it (``src/peers.py fqe``) ``fqe_estimate`` (NaN where missing)."""
    rows = []
    metrics = (
        "success_rate", "mean_episode_length", "time_train_s", "policy_value", "model_survival",
        "fqe_estimate",
    )  # fmt: skip
    for run in peers.runs:
        base = {
            "run_id": run.info.run_id,
            "run_name": run.info.run_name or run.info.run_id,
            "mode": run.data.tags.get("mode", ""),
            "seed": _seed(run),
            "algorithm": run.data.params.get("peer.algorithm", ""),
            "n_steps": run.data.params.get("peer.n_steps", ""),
            **{k: run.data.params.get(k, "") for k in group_by},
        }
        per_step: dict[int, dict[str, float]] = {}
        for name in metrics:
            for m in sorted(
                client.get_metric_history(run.info.run_id, name),
                key=lambda m: (m.step, m.timestamp),
            ):
                per_step.setdefault(int(m.step), {})[name] = float(m.value)
        rows.extend({**base, "step": step, **v} for step, v in sorted(per_step.items()))
    return pd.DataFrame(rows, columns=[*PEER_COLUMNS, *group_by, "step", *metrics])
