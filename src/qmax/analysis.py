"""Analysis of a sweep, read from the MLflow store only: Figure 1, Figure 2, correlations and
policy selection, written as a report folder and logged back to MLflow as an *analysis run*.

The one MLflow reader of the project. It never looks at a run's memory or output folder: every
number comes from the tracking store (metric histories with ``step = iteration``, the probe
artifacts ``probe/grid.npz`` and ``probe/probe_iter_NNN.npz``). The layers:

* reading: :func:`open_store`, :func:`select_runs` (a sweep, tag filters, the settings check),
  :func:`iteration_table` (one row per run and iteration), :func:`load_probe`;
  :func:`load_runs` does the first three in one call;
* pure statistics on that table: :func:`correlations`, :func:`select_policies`,
  :func:`selection_summary`, :func:`convergence`;
* one function per figure: :func:`figure_probe` (Figure 1), :func:`figure_targets_success`
  (Figure 2); both return a ``matplotlib.figure.Figure`` drawn on the Agg canvas (no pyplot, no
  global backend change);
* :func:`write_report` and :func:`log_report` (the analysis run: tag ``qmax.analysis=true``).

Every problem a person can fix raises an :class:`AnalysisError` subclass whose message says what
was searched, what was found and what to change.
"""

from __future__ import annotations

import json
import re
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

PROJECT_ROOT = Path(__file__).resolve().parents[2]
ANALYSIS_TAG = "qmax.analysis"  # tag of the analysis runs: never part of a sweep's data
# Metrics every analysed run must have: the figures and tables are built from these.
REQUIRED_METRICS = ("target_mean", "policy_value", "fit_val_mse", "success_rate")
# Column order of the per-iteration table (other metrics follow alphabetically).
METRIC_ORDER = (
    "target_mean",
    "policy_value",
    "success_rate",
    "mean_episode_length",
    "fit_train_mse",
    "fit_val_mse",
    "fit_epochs",
    "fit_best_epoch",
    "action_gap_median",
    "greedy_changed",
    "time_fit_s",
    "time_rollout_s",
    "time_eval_s",
    "time_iteration_s",
)
MODE_ORDER = ("baseline", "max", "fqi")  # rows / series order of the figures
# Params allowed to differ between the runs of one analysis (what a sweep varies, where results go).
IGNORED_PARAMS = ("seed", "mode", "tracking", "dataset.cache_dir", "resume", "threads")
RUN_COLUMNS = ("run_id", "run_name", "mode", "seed", "dynamics")
SELECTED_WITHIN = 0.01  # a selected policy "is as good as the best" within this success rate
SETTLE_RTOL = 1e-3  # "the target mean has levelled off": relative change below 0.1 % from then on
# Settings quoted in the summary (if present).
QUOTED_PARAMS = (
    "iterations",
    "dynamics.name",
    "rollout.horizon",
    "rollout.gamma",
    "dataset.size",
    "eval.episodes",
    "eval.steps",
    "fit.warm_start",
    "fit.max_epochs",
    "fit.patience",
)

# Okabe-Ito colours (colour-blind safe) + distinct markers and line styles (greyscale safe).
_COLOURS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 1)), (0, (3, 2, 1, 2, 1, 2)))
_ACTION_STYLE = (  # Figure 1: action 0 / action 1
    {"color": "#000000", "linestyle": "-", "label": "action 0 (push left)"},
    {"color": "#E69F00", "linestyle": "--", "label": "action 1 (push right)"},
)
DPI = 150


# -- errors ---------------------------------------------------------------------------------------
class AnalysisError(RuntimeError):
    """A problem with the selection or the store that the person running the analysis can fix."""


class StoreError(AnalysisError):
    """The tracking store cannot be read (bad URI, missing SQLite file, unreachable server)."""


class NoRunsError(AnalysisError):
    """The experiment, the sweep or the filters select no run."""


class MissingMetricError(AnalysisError):
    """A selected run lacks a metric the analysis needs."""


class MissingArtifactError(AnalysisError):
    """A selected run lacks an artifact the analysis needs (the Figure 1 probe)."""


class MixedSettingsError(AnalysisError):
    """The selected runs differ in settings other than seed and mode."""


# -- reading the store ----------------------------------------------------------------------------
def default_uri(project_root: Path = PROJECT_ROOT) -> str:
    """``$MLFLOW_TRACKING_URI`` if set, else the project's embedded SQLite store (the same
    resolution as the training runs')."""
    from qmax.tracking import resolve_uri

    return resolve_uri(None, project_root)


def open_store(uri: str):
    """An ``MlflowClient`` on an existing store, or :class:`StoreError`.

    Reading never creates a store: a SQLite URI must name an existing file (MLflow would
    otherwise create an empty database), a file store an existing folder, and a server must
    answer.
    """
    from mlflow.tracking import MlflowClient

    from qmax.tracking import fail_fast_http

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


def list_sweeps(client, exp_id: str) -> pd.DataFrame:
    """The sweeps of an experiment: ``sweep, runs, finished, last_start`` (newest first)."""
    rows = [
        {
            "sweep": r.data.tags.get("sweep", ""),
            "finished": r.info.status == "FINISHED",
            "start": r.info.start_time or 0,
        }
        for r in _all_runs(client, [exp_id])
        if not is_analysis(r)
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
            if not is_analysis(r) and r.data.tags.get("sweep"):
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
    (they become extra columns); any other differing key raises :class:`MixedSettingsError`
    naming the key, its values and which runs have them.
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


def _mode_rank(mode: str) -> int:
    return MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER)


def _sort_key_value(value: str) -> tuple:
    try:
        return (0, float(value), value)
    except (TypeError, ValueError):
        return (1, 0.0, str(value))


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
    in_sweep = [r for r in candidates if r.data.tags.get("sweep") in sweeps and not is_analysis(r)]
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
        missing = [m for m in REQUIRED_METRICS if m not in run.data.metrics]
        if missing:
            raise MissingMetricError(
                f"run {rname!r} ({rid}, status {run.info.status}) has no metric "
                f"{', '.join(missing)} (it has: {sorted(run.data.metrics) or 'none'}); the "
                "analysis needs " + ", ".join(REQUIRED_METRICS) + ". Exclude the run with "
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


def load_probe(client, run_id: str, iterations: Sequence[int]) -> tuple[np.ndarray, dict]:
    """``theta (P,)`` and ``{iteration: targets (2, P)}`` of one run, from its probe artifacts."""
    from mlflow.exceptions import MlflowException

    def fetch(path: str, tmp: str) -> dict[str, np.ndarray]:
        try:
            local = client.download_artifacts(run_id, path, tmp)
        except (MlflowException, OSError) as err:
            raise MissingArtifactError(
                f"run {run_id} has no artifact {path!r} (Figure 1 needs probe/grid.npz and "
                f"probe/probe_iter_NNN.npz): {err}"
            ) from err
        with np.load(local) as npz:
            return {k: npz[k] for k in npz.files}

    with tempfile.TemporaryDirectory() as tmp:
        theta = fetch("probe/grid.npz", tmp)["theta"]
        targets = {i: fetch(f"probe/probe_iter_{i:03d}.npz", tmp)["targets"] for i in iterations}
    return theta, targets


# -- statistics (pure functions of the per-iteration table) ----------------------------------------
def _series_keys(table: pd.DataFrame, group_by: Sequence[str]) -> list[str]:
    return [*group_by, "mode"]


def series_label(mode: str, group_values: Mapping[str, Any] | None = None) -> str:
    """``max`` or ``max, rollout.horizon=30``: the legend and row name of one series."""
    extra = ", ".join(f"{k}={v}" for k, v in (group_values or {}).items())
    return f"{mode}, {extra}" if extra else mode


def _iter_series(table: pd.DataFrame, group_by: Sequence[str]):
    """``(label, sub-table)`` per group and mode, in figure order."""
    keys = _series_keys(table, group_by)
    combos = table[keys].drop_duplicates().to_dict("records")
    combos.sort(
        key=lambda c: (
            tuple(_sort_key_value(c[k]) for k in group_by),
            _mode_rank(c["mode"]),
            c["mode"],
        )
    )
    for combo in combos:
        mask = np.logical_and.reduce([table[k] == v for k, v in combo.items()])
        yield series_label(combo["mode"], {k: combo[k] for k in group_by}), combo, table[mask]


def pearson(x: Sequence[float], y: Sequence[float]) -> float:
    """Pearson's r, NaN when undefined (fewer than 2 points or a constant input)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if len(x) < 2:
        return float("nan")
    dx, dy = x - x.mean(), y - y.mean()
    denom = np.sqrt((dx * dx).sum() * (dy * dy).sum())
    if denom == 0 or not np.isfinite(denom):
        return float("nan")
    return float(np.clip((dx * dy).sum() / denom, -1.0, 1.0))


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rho: Pearson's r of the average ranks (ties share their mean rank)."""
    rx = pd.Series(np.asarray(x, dtype=float)).rank(method="average")
    ry = pd.Series(np.asarray(y, dtype=float)).rank(method="average")
    return pearson(rx.to_numpy(), ry.to_numpy())


def _undefined_note(x: np.ndarray, y: np.ndarray, x_name: str, y_name: str) -> str:
    if len(x) < 2:
        return f"undefined: {len(x)} point(s)"
    notes = [
        f"{name} is constant ({v[0]:g})"
        for name, v in ((x_name, x), (y_name, y))
        if np.all(v == v[0])
    ]
    return "undefined: " + " and ".join(notes) if notes else ""


def correlations(
    table: pd.DataFrame,
    x_metrics: Sequence[str] = ("fit_val_mse", "target_mean", "policy_value"),
    y_metric: str = "success_rate",
    group_by: Sequence[str] = (),
    pooled: bool = True,
) -> pd.DataFrame:
    """Pearson and Spearman coefficients of ``y_metric`` against each of ``x_metrics``.

    One point per run and iteration (rows where either value is missing are dropped); one row
    per group, mode and x metric, plus ``mode="all"`` pooling the modes if ``pooled``.
    Columns: ``<group-by>, mode, x, y, n, pearson, spearman, note`` (``note`` says why a
    coefficient is NaN).
    """
    parts = [(combo, sub) for _, combo, sub in _iter_series(table, group_by)]
    if pooled and table["mode"].nunique() > 1:
        for gvals in (
            table[list(group_by)].drop_duplicates().to_dict("records") if group_by else [{}]
        ):
            mask = np.logical_and.reduce(
                [table[k] == v for k, v in gvals.items()] or [np.ones(len(table), bool)]
            )
            parts.append(({**gvals, "mode": "all"}, table[mask]))
    rows = []
    for combo, sub in parts:
        for x_name in x_metrics:
            pts = sub[[x_name, y_metric]].dropna()
            x, y = pts[x_name].to_numpy(float), pts[y_metric].to_numpy(float)
            rows.append(
                {
                    **combo,
                    "x": x_name,
                    "y": y_metric,
                    "n": len(pts),
                    "pearson": pearson(x, y),
                    "spearman": spearman(x, y),
                    "note": _undefined_note(x, y, x_name, y_metric),
                }
            )
    return pd.DataFrame(
        rows, columns=[*group_by, "mode", "x", "y", "n", "pearson", "spearman", "note"]
    )


def select_policies(
    table: pd.DataFrame, group_by: Sequence[str] = (), within: float = SELECTED_WITHIN
) -> pd.DataFrame:
    """Policy selection per run: the iteration with the highest ``policy_value`` (ties -> the
    earliest), its success rate, and the run's best and final success rates.

    ``selected_within`` is True when ``best_success - selected_success <= within``.
    """
    rows = []
    for run_id, run in table.groupby("run_id", sort=False):
        run = run.sort_values("iteration")
        pv = run.dropna(subset=["policy_value"])
        sel = pv.loc[pv["policy_value"].idxmax()] if len(pv) else None  # first max: earliest
        succ = run.dropna(subset=["success_rate"])
        best = succ.loc[succ["success_rate"].idxmax()] if len(succ) else None
        final = run.iloc[-1]
        first = run.iloc[0]
        selected_success = float(sel["success_rate"]) if sel is not None else float("nan")
        best_success = float(best["success_rate"]) if best is not None else float("nan")
        rows.append(
            {
                "run_id": run_id,
                "run_name": first["run_name"],
                "mode": first["mode"],
                "seed": first["seed"],
                "dynamics": first["dynamics"],
                **{k: first[k] for k in group_by},
                "iterations": len(run),
                "selected_iteration": int(sel["iteration"]) if sel is not None else -1,
                "selected_policy_value": float(sel["policy_value"]) if sel is not None else np.nan,
                "selected_success": selected_success,
                "best_iteration": int(best["iteration"]) if best is not None else -1,
                "best_success": best_success,
                "final_iteration": int(final["iteration"]),
                "final_success": float(final["success_rate"]),
                "regret": best_success - selected_success,
                "selected_within": bool(best_success - selected_success <= within + 1e-12),
            }
        )
    return pd.DataFrame(rows)


def selection_summary(selection: pd.DataFrame, group_by: Sequence[str] = ()) -> pd.DataFrame:
    """Per group and mode: runs, mean and sample std (ddof=1) over runs of the selected, final and
    best success rates, and how many runs select a policy within the tolerance of their best."""
    rows = []
    for _, combo, sub in _iter_series(selection, group_by):
        row = {**combo, "runs": len(sub), "seeds": " ".join(str(s) for s in sub["seed"])}
        for col in ("selected_success", "final_success", "best_success"):
            row[f"{col}_mean"] = float(sub[col].mean())
            row[f"{col}_std"] = float(sub[col].std(ddof=1)) if len(sub) > 1 else float("nan")
        row["selected_within"] = int(sub["selected_within"].sum())
        rows.append(row)
    return pd.DataFrame(rows)


def settle_iteration(values: Sequence[float], rtol: float = SETTLE_RTOL) -> int | None:
    """The first iteration ``i`` after which every step changes by under ``rtol`` relative:
    ``|v_j - v_{j-1}| < rtol |v_{j-1}|`` for all ``j > i``. None when even the last step changes
    more (not levelled off within the run) or there is only one value."""
    v = np.asarray(values, dtype=float)
    if len(v) < 2:
        return None
    big = np.abs(np.diff(v)) >= rtol * np.abs(v[:-1])  # big[j-1]: step j-1 -> j
    if big[-1]:
        return None
    last_big = np.flatnonzero(big)
    return int(last_big[-1] + 1) if len(last_big) else 0


def convergence(
    table: pd.DataFrame, group_by: Sequence[str] = (), rtol: float = SETTLE_RTOL
) -> pd.DataFrame:
    """Per run: how many iterations have a lower ``target_mean`` than the previous one, and the
    iteration after which it changes by under ``rtol`` relative (see :func:`settle_iteration`)."""
    rows = []
    for run_id, run in table.groupby("run_id", sort=False):
        run = run.sort_values("iteration").dropna(subset=["target_mean"])
        tm = run["target_mean"].to_numpy(float)
        pv = run["policy_value"].to_numpy(float)
        it = run["iteration"].to_numpy()
        settle = settle_iteration(tm, rtol)
        first = run.iloc[0]
        rows.append(
            {
                "run_id": run_id,
                "run_name": first["run_name"],
                "mode": first["mode"],
                "seed": first["seed"],
                **{k: first[k] for k in group_by},
                "steps": max(len(tm) - 1, 0),
                "decreases": int((np.diff(tm) < 0).sum()),
                "largest_decrease": float(max(0.0, -np.diff(tm).min())) if len(tm) > 1 else 0.0,
                "settled_after": int(it[settle]) if settle is not None else np.nan,
                "target_mean_first": float(tm[0]),
                "target_mean_final": float(tm[-1]),
                "policy_value_final": float(pv[-1]),
                "gap_final": float(tm[-1] - pv[-1]),
            }
        )
    return pd.DataFrame(rows)


def probe_iterations(available: Sequence[int], count: int = 4) -> list[int]:
    """``count`` iterations evenly spread over ``available`` (first and last included)."""
    avail = sorted(set(int(i) for i in available))
    if len(avail) <= count:
        return avail
    picks = np.round(np.linspace(0, len(avail) - 1, count)).astype(int)
    return [avail[j] for j in sorted(set(picks))]


# -- figures ------------------------------------------------------------------------------------
def _new_figure(width: float, height: float):
    """A Figure on the Agg canvas (no pyplot state, the global backend is left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def series_styles(combos: Sequence[Mapping[str, Any]], group_by: Sequence[str] = ()) -> list[dict]:
    """A style per series (``{"mode": ..., <group-by>: ...}``), readable in greyscale too.

    Without groups a mode keeps one colour, marker and line style in every figure (baseline:
    blue circles, solid; max: vermillion squares, dashed; fqi: green triangles, dash-dot). With
    groups the marker still says the mode, the line style and the marker fill say the group.
    """
    groups = sorted(
        {tuple(c[k] for k in group_by) for c in combos},
        key=lambda g: tuple(_sort_key_value(v) for v in g),
    )
    modes = sorted({c["mode"] for c in combos}, key=lambda m: (_mode_rank(m), m))
    styles = []
    for j, combo in enumerate(combos):
        m = (
            MODE_ORDER.index(combo["mode"])
            if combo["mode"] in MODE_ORDER
            else modes.index(combo["mode"])
        )
        g = groups.index(tuple(combo[k] for k in group_by))
        c, ls, filled = (j, g, g % 2 == 1) if group_by else (m, m, m % 2 == 1)
        styles.append(
            {
                "color": _COLOURS[c % len(_COLOURS)],
                "marker": _MARKERS[m % len(_MARKERS)],
                "linestyle": _LINESTYLES[ls % len(_LINESTYLES)],
                "filled": filled,
            }
        )
    return styles


@dataclass(frozen=True)
class ProbeRow:
    """One row of Figure 1: a series' run at the chosen seed and its probe targets."""

    label: str
    run_name: str
    theta: np.ndarray  # (P,) probe pole angles, rad
    targets: dict[int, np.ndarray]  # iteration -> (2, P) targets of actions 0 and 1


def figure_probe(rows: Sequence[ProbeRow], seed: int | str):
    """Figure 1: targets over the probe pole angles; one row per series, one column per chosen
    iteration, the two actions as two lines. All panels share both axes."""
    ncols = max(len(r.targets) for r in rows)
    nrows = len(rows)
    fig = _new_figure(3.0 * ncols + 0.6, 2.4 * nrows + 0.9)
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)
    for r, row in enumerate(rows):
        for c in range(ncols):
            ax = axes[r][c]
            if c >= len(row.targets):
                ax.set_visible(False)
                continue
            it = sorted(row.targets)[c]
            y = row.targets[it]
            for a in (0, 1):
                ax.plot(row.theta, y[a], linewidth=1.4, **_ACTION_STYLE[a])
            ax.set_title(f"{row.label}: iteration {it}", fontsize=9)
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel("target y (return)")
            if r == nrows - 1:
                ax.set_xlabel("pole angle θ (rad)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=2, frameon=False)
    fig.suptitle(
        "Figure 1: Q-targets of the probe states (pole angle θ, other state variables 0), "
        f"seed {seed}",
        fontsize=11,
    )
    return fig


def _corr_text(corr: pd.DataFrame, combo: Mapping[str, Any], x: str) -> str:
    if corr is None or corr.empty:
        return ""
    mask = np.logical_and.reduce([corr[k] == v for k, v in combo.items()] + [corr["x"] == x])
    hit = corr[mask]
    if hit.empty:
        return ""
    row = hit.iloc[0]

    def f(v: float) -> str:
        return "n/a" if np.isnan(v) else f"{v:+.2f}"

    return f" (r={f(row.pearson)}, ρ={f(row.spearman)}, n={row.n})"


def figure_targets_success(
    table: pd.DataFrame, corr: pd.DataFrame | None = None, group_by: Sequence[str] = ()
):
    """Figure 2: (a) target mean per iteration, mean over seeds with a min-max band; (b) success
    rate against validation fit error; (c) success rate against target mean and against policy
    value. One point per iteration and run in (b), (c); Pearson r and Spearman ρ in the legends,
    which sit under the panels (never on the data)."""
    from matplotlib.ticker import MaxNLocator

    series = list(_iter_series(table, group_by))
    styles = series_styles([combo for _, combo, _ in series], group_by)
    legend_h = 0.04 + 0.07 * (len(series) + 1)  # a legend row, relative to a panel's height
    fig = _new_figure(11.0, 7.6 + 3.6 * legend_h)
    gs = fig.add_gridspec(4, 2, height_ratios=[1, legend_h, 1, legend_h])
    ax_a, ax_b = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    ax_c1, ax_c2 = fig.add_subplot(gs[2, 0]), fig.add_subplot(gs[2, 1])
    legend_axes = {ax: fig.add_subplot(gs[row, col]) for ax, row, col in
                   ((ax_a, 1, 0), (ax_b, 1, 1), (ax_c1, 3, 0), (ax_c2, 3, 1))}  # fmt: skip

    n_iter = table["iteration"].nunique()
    markevery = max(1, n_iter // 12)
    for (label, _, sub), st in zip(series, styles, strict=True):
        g = sub.groupby("iteration")["target_mean"]
        stats = pd.DataFrame({"mean": g.mean(), "min": g.min(), "max": g.max()})
        ax_a.fill_between(
            stats.index, stats["min"], stats["max"], color=st["color"], alpha=0.15, linewidth=0
        )
        for edge in ("min", "max"):  # the band's edges in the series' line style (greyscale)
            ax_a.plot(stats.index, stats[edge], color=st["color"], linestyle=st["linestyle"],
                      linewidth=0.7, alpha=0.7)  # fmt: skip
        n_seeds = sub["run_id"].nunique()
        ax_a.plot(
            stats.index,
            stats["mean"],
            color=st["color"],
            linestyle=st["linestyle"],
            marker=st["marker"],
            markevery=markevery,
            markersize=5,
            markerfacecolor=st["color"] if st["filled"] else "white",
            label=f"{label} ({n_seeds} seed{'s' if n_seeds != 1 else ''})",
        )
    ax_a.set_title("(a) target mean per iteration", fontsize=10)
    ax_a.set_xlabel("iteration i")
    ax_a.set_ylabel("target mean, mean of y_i (return)")
    ax_a.xaxis.set_major_locator(MaxNLocator(integer=True))

    panels = (
        (ax_b, "fit_val_mse", "(b) success rate vs validation fit error",
         "validation MSE of the fit of Q_i (return²)"),
        (ax_c1, "target_mean", "(c) success rate vs target mean", "target mean (return)"),
        (ax_c2, "policy_value", "(c) success rate vs policy value",
         "policy value of π_i (rollout return)"),
    )  # fmt: skip
    for ax, x_name, title, xlabel in panels:
        for (label, combo, sub), st in zip(series, styles, strict=True):
            pts = sub[[x_name, "success_rate"]].dropna()
            ax.scatter(
                pts[x_name],
                pts["success_rate"],
                s=22,
                marker=st["marker"],
                facecolors=st["color"] if st["filled"] else "none",
                edgecolors=st["color"],
                alpha=0.75,
                linewidths=1.0,
                label=label + _corr_text(corr, combo, x_name),
            )
        xs = table[x_name].dropna()
        if x_name == "fit_val_mse" and len(xs) and xs.min() > 0 and xs.max() / xs.min() > 100:
            ax.set_xscale("log")
            xlabel += ", log scale"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("success rate (fraction of episodes)")
        ax.set_ylim(-0.05, 1.05)
    for ax, leg_ax in legend_axes.items():
        ax.grid(True, alpha=0.3)
        leg_ax.axis("off")
        handles, labels = ax.get_legend_handles_labels()
        title = (
            "line: mean over seeds, band: min-max"
            if ax is ax_a
            else "r: Pearson, ρ: Spearman, n: points"
        )
        leg_ax.legend(handles, labels, loc="upper center", fontsize=8, title=title,
                      title_fontsize=8, frameon=False)  # fmt: skip
    fig.suptitle(
        "Figure 2: targets, fit error and policy performance (one point per iteration and run)",
        fontsize=11,
    )
    return fig


def save_figure(fig, out_dir: Path, stem: str) -> list[Path]:
    """``stem.png`` (DPI) and ``stem.pdf`` in ``out_dir``."""
    paths = [out_dir / f"{stem}.png", out_dir / f"{stem}.pdf"]
    # The constrained layout of a first draw can predate the final tick labels (a y label then
    # sticks out of the figure); one draw beforehand settles it.
    fig.draw_without_rendering()
    for p in paths:
        fig.savefig(p, dpi=DPI)
    return paths


# -- the report -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Report:
    """What :func:`write_report` produced."""

    out_dir: Path
    files: list[Path]
    table: pd.DataFrame
    correlations: pd.DataFrame
    selection: pd.DataFrame
    summary: pd.DataFrame
    convergence: pd.DataFrame
    probe_seed: int | str
    probe_rows: list[ProbeRow]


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
        theta, targets = load_probe(client, run_id, wanted)
        rows.append(ProbeRow(label, runs["run_name"].iloc[0], theta, targets))
    return seed, rows


def _pm(mean: float, std: float, digits: int = 3) -> str:
    if np.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f}" if np.isnan(std) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _seed_list(seeds: pd.Series) -> str:
    return ", ".join(str(s) for s in sorted(seeds.unique(), key=lambda s: _sort_key_value(str(s))))


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _mean_std(values: pd.Series, digits: int = 3) -> str:
    """``mean ± sample std`` (just the mean for one value)."""
    std = values.std(ddof=1) if len(values) > 1 else float("nan")
    return _pm(float(values.mean()), float(std), digits)


def _md_table(df: pd.DataFrame, floatfmt: str = ".3f") -> str:
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "n/a" if np.isnan(v) else format(v, floatfmt)
        return str(v).replace("|", "\\|")

    head = "| " + " | ".join(df.columns) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    body = ["| " + " | ".join(cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, sep, *body])


def summary_markdown(report_data: dict, selection: Selection) -> str:
    """summary.md: the numbers of the report in sentences a reader of the paper would check."""
    table: pd.DataFrame = report_data["table"]
    corr: pd.DataFrame = report_data["correlations"]
    sel: pd.DataFrame = report_data["selection"]
    summ: pd.DataFrame = report_data["summary"]
    conv: pd.DataFrame = report_data["convergence"]
    gb = list(selection.group_by)
    lines = [f"# Analysis of sweep `{selection.sweep}`", ""]
    per_series = [
        f"{label}: seeds {_seed_list(sub['seed'])}, iterations "
        f"{int(sub['iteration'].min())}..{int(sub['iteration'].max())}"
        for label, _, sub in _iter_series(table, gb)
    ]
    status = "all statuses" if selection.include_unfinished else "FINISHED"
    lines += [
        f"- Store: `{selection.uri}`, experiment `{selection.experiment}`.",
        f"- Runs: {table['run_id'].nunique()} ({status}); " + "; ".join(per_series) + ".",
    ]
    if selection.filters:
        lines.append(f"- Filters: {selection.filters}.")
    if gb:
        lines.append(f"- Grouped by (allowed to differ): {', '.join(gb)}.")
    quoted = {k: selection.shared_params[k] for k in QUOTED_PARAMS if k in selection.shared_params}
    if quoted:
        lines.append("- Settings: " + ", ".join(f"{k}={v}" for k, v in quoted.items()) + ".")
    versions = sorted({r.data.tags.get("code_version", "?") for r in selection.runs})
    if len(versions) > 1:
        lines.append(
            f"- **Warning**: the runs come from {len(versions)} code versions: {versions}."
        )
    dup = table.drop_duplicates("run_id").groupby([*gb, "mode", "seed"]).size()
    if (dup > 1).any():
        lines.append(
            "- **Warning**: some (mode, seed) pairs have several runs (e.g. resume=never reruns); "
            "they count separately in the means: "
            + ", ".join(str(k) for k in dup[dup > 1].index)
            + "."
        )

    lines += ["", "## Policy selection", ""]
    lines.append(
        "For each run the selected policy is the iteration with the highest `policy_value` (the "
        "model-based value of π_i on the dataset's states; ties go to the earliest iteration). "
        f"'Within' counts runs whose selected policy's success rate is within {SELECTED_WITHIN} "
        "of the run's best iteration. Mean ± sample standard deviation (ddof=1) over runs."
    )
    lines.append("")
    for label, _, sub in _iter_series(summ, gb):
        row = sub.iloc[0]

        def pm(col: str, row=row) -> str:
            return _pm(row[f"{col}_mean"], row[f"{col}_std"])

        lines.append(
            f"- **{label}** ({_plural(row['runs'], 'run')}, seeds {row['seeds']}): the selected "
            f"policy succeeds in {pm('selected_success')} of the episodes; the final "
            f"iteration's policy in {pm('final_success')}; the best iteration's in "
            f"{pm('best_success')}. "
            f"{row['selected_within']} of {_plural(row['runs'], 'run')} select a policy within "
            f"{SELECTED_WITHIN} of their best."
        )
    lines += ["", "Per run:", ""]
    cols = [*gb, "mode", "seed", "selected_iteration", "selected_policy_value", "selected_success",
            "best_iteration", "best_success", "final_success", "selected_within"]  # fmt: skip
    lines.append(_md_table(sel[cols]))

    lines += ["", "## Target mean (Figure 2a)", ""]
    lines.append(
        "A decrease is an iteration whose target mean is lower than the previous one's. The gap "
        "is target mean - policy value at the last iteration: 0 in baseline mode, the running "
        "max's excess over the current policy's own value in max mode, bootstrapping's "
        "over-estimation (negative: under-estimation) in fqi mode."
    )
    lines.append("")
    for label, combo, sub in _iter_series(conv, gb):
        n_dec, n_steps = int(sub["decreases"].sum()), int(sub["steps"].sum())
        s = (
            f"- **{label}**: the target mean decreased at {n_dec} of {n_steps} iteration steps "
            f"over {_plural(len(sub), 'run')}"
        )
        if combo["mode"] == "max":
            s += " (the running max allows none)"
        if n_dec:
            s += f"; largest decrease {sub['largest_decrease'].max():.3g}"
        s += f"; final target mean {_mean_std(sub['target_mean_final'], 2)}"
        s += f", final gap {_mean_std(sub['gap_final'], 2)}"
        if combo["mode"] == "max":
            per_seed = ", ".join(
                f"seed {r['seed']}: "
                + (
                    f"after iteration {int(r['settled_after'])}"
                    if not np.isnan(r["settled_after"])
                    else "not within the run"
                )
                for r in sub.to_dict("records")
            )
            s += (
                f"; it levels off (relative change below {SETTLE_RTOL:.1%} from then on) in "
                f"{sub['settled_after'].notna().sum()} of {_plural(len(sub), 'run')} ({per_seed})"
            )
        lines.append(s + ".")

    lines += ["", "## Correlations (Figure 2b, 2c)", ""]
    lines.append(
        "Success rate against each quantity, one point per iteration and run; Pearson r on the "
        "raw values, Spearman ρ = Pearson r of the average ranks. `n/a`: undefined (see note)."
    )
    lines.append("")
    names = {"fit_val_mse": "validation fit error", "target_mean": "target mean",
             "policy_value": "policy value"}  # fmt: skip
    for label, _combo, sub in _iter_series(corr, gb):
        parts = []
        for r in sub.itertuples(index=False):
            val = r.note or f"r = {r.pearson:+.3f}, ρ = {r.spearman:+.3f}"
            parts.append(f"{names.get(r.x, r.x)}: {val} (n = {r.n})")
        lines.append(f"- **{label}**: " + "; ".join(parts) + ".")
    lines += ["", "## Files", ""]
    lines += [f"- `{p}`" for p in report_data["files"]]
    lines.append("")
    return "\n".join(lines)


def write_report(
    client,
    selection: Selection,
    out_dir: Path,
    *,
    seed: int | str | None = None,
    iterations: Sequence[int] | None = None,
    table: pd.DataFrame | None = None,
) -> Report:
    """Build every table and figure of ``selection`` and write them to ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gb = list(selection.group_by)
    if table is None:
        table = iteration_table(client, selection)
    corr = correlations(table, group_by=gb)
    sel = select_policies(table, group_by=gb)
    summ = selection_summary(sel, group_by=gb)
    conv = convergence(table, group_by=gb)
    probe_seed, rows = probe_rows(client, selection, table, seed, iterations)

    files: list[Path] = []
    fig1 = figure_probe(rows, probe_seed)
    files += save_figure(fig1, out_dir, "figure1_probe_targets")
    fig2 = figure_targets_success(table, corr, gb)
    files += save_figure(fig2, out_dir, "figure2_targets_success")
    for name, df in (
        ("iterations.csv", table),
        ("selection.csv", sel),
        ("selection_summary.csv", summ),
        ("correlations.csv", corr),
        ("convergence.csv", conv),
    ):
        df.to_csv(out_dir / name, index=False)
        files.append(out_dir / name)
    meta = {
        "tracking_uri": selection.uri,
        "experiment": selection.experiment,
        "sweep": selection.sweep,
        "filters": selection.filters,
        "group_by": gb,
        "include_unfinished": selection.include_unfinished,
        "runs": [r.info.run_id for r in selection.runs],
        "figure1": {"seed": str(probe_seed), "rows": {r.label: sorted(r.targets) for r in rows}},
        "shared_params": selection.shared_params,
    }
    (out_dir / "selection.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    files.append(out_dir / "selection.json")
    files.append(out_dir / "summary.md")
    data = {"table": table, "correlations": corr, "selection": sel, "summary": summ,
            "convergence": conv, "files": [p.name for p in files]}  # fmt: skip
    (out_dir / "summary.md").write_text(summary_markdown(data, selection))
    return Report(out_dir, files, table, corr, sel, summ, conv, probe_seed, rows)


def _summary_metrics(summary: pd.DataFrame, group_by: Sequence[str]) -> dict[str, float]:
    """``<series>/selected_success_mean`` etc.: the headline numbers as analysis-run metrics."""
    out = {}
    for row in summary.to_dict("records"):
        label = series_label(row["mode"], {k: row[k] for k in group_by})
        prefix = re.sub(r"[^A-Za-z0-9_.\- /]", "_", label.replace(", ", "/"))
        for col in ("selected_success", "final_success", "best_success"):
            for stat in ("mean", "std"):
                value = row[f"{col}_{stat}"]
                if not np.isnan(value):
                    out[f"{prefix}/{col}_{stat}"] = float(value)
        out[f"{prefix}/selected_within"] = float(row["selected_within"])
        out[f"{prefix}/runs"] = float(row["runs"])
    return out


def _truncate(text: str, limit: int = 7900) -> str:
    """The run description (MLflow caps a tag value at 8000 characters)."""
    if len(text) <= limit:
        return text
    return text[:limit] + "\n\n... (truncated: the artifact summary.md has it all)\n"


def log_report(selection: Selection, report: Report, run_name: str | None = None) -> str:
    """Log ``report`` as an analysis run in the sweep's experiment; returns its run id.

    Tags: ``qmax.analysis=true``, ``sweep=<sweep>``, and the summary as the run's description;
    artifacts: every report file (the figures show in the MLflow UI next to the runs). The
    runs loader never selects such a run.
    """
    from mlflow.tracking import MlflowClient

    from qmax.tracking import FINISHED, RunLog

    client = MlflowClient(tracking_uri=selection.uri)
    name = run_name or f"analysis sweep={Path(selection.sweep).name}"
    tags = {
        ANALYSIS_TAG: "true",
        "sweep": selection.sweep,
        "mlflow.note.content": _truncate((report.out_dir / "summary.md").read_text()),
    }
    params = {
        "analysis.sweep": selection.sweep,
        "analysis.filters": json.dumps(selection.filters) if selection.filters else "{}",
        "analysis.group_by": ",".join(selection.group_by) or "-",
        "analysis.runs": len(selection.runs),
        "analysis.figure1_seed": report.probe_seed,
        "analysis.include_unfinished": selection.include_unfinished,
    }
    run_log = RunLog.create(client, selection.experiment_id, name, tags, params)
    try:
        run_log.log_iteration(0, _summary_metrics(report.summary, selection.group_by))
        for path in report.files:
            run_log.log_file(path)
    except BaseException:
        run_log.end("FAILED")
        raise
    run_log.end(FINISHED)
    return run_log.run_id
