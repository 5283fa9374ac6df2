"""Pure statistics on the per-iteration table (one row per run and iteration, see
:func:`qmax.analysis.store.iteration_table`): correlations, policy selection, convergence, and the
series (group and mode) helpers the figures and the report share. No MLflow here."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from qmax.analysis.errors import MissingMetricError
from qmax.choices import MODES as MODE_ORDER  # rows / series order of the figures
from qmax.choices import SELECT_BY, probe_iterations  # noqa: F401 (the analysis names them)

SELECTED_WITHIN = 0.01  # a selected policy "is as good as the best" within this success rate
SETTLE_RTOL = 1e-3  # "the target mean has levelled off": relative change below 0.1 % from then on


def _mode_rank(mode: str) -> int:
    return MODE_ORDER.index(mode) if mode in MODE_ORDER else len(MODE_ORDER)


def _sort_key_value(value: str) -> tuple:
    try:
        return (0, float(value), value)
    except (TypeError, ValueError):
        return (1, 0.0, str(value))


def _seed_list(seeds: pd.Series) -> str:
    return ", ".join(str(s) for s in sorted(seeds.unique(), key=lambda s: _sort_key_value(str(s))))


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


def performance_metric(table: pd.DataFrame) -> str:
    """What the figures and correlations put on their y axis: ``success_rate`` where any run had
    a simulator, else (every run ``eval=none``) the offline ``model_survival``."""
    has = lambda m: m in table and table[m].notna().any()  # noqa: E731
    return "success_rate" if has("success_rate") or not has("model_survival") else "model_survival"


def select_policies(
    table: pd.DataFrame,
    group_by: Sequence[str] = (),
    within: float = SELECTED_WITHIN,
    by: str = "policy_value",
) -> pd.DataFrame:
    """Policy selection per run: the iteration with the highest ``by`` (``policy_value``, the
    paper's, or ``model_survival``; ties -> the earliest), its success rate, and the run's best
    and final success rates.

    ``selected_within`` is True when ``best_success - selected_success <= within``.
    """
    if by not in SELECT_BY:
        raise ValueError(f"select by one of {SELECT_BY}, got {by!r}")
    if by not in table:
        raise MissingMetricError(
            f"--select-by {by}: the runs have no `{by}` metric"
            + (
                " (the true equations with a simulator log it only with eval.survival=true)"
                if by == "model_survival"
                else " (runs of an older version?)"
            )
        )
    rows = []
    for run_id, run in table.groupby("run_id", sort=False):
        run = run.sort_values("iteration")
        pv = run.dropna(subset=[by])
        sel = pv.loc[pv[by].idxmax()] if len(pv) else None  # first max: earliest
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
                "selected_by": by,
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


RELIABLE = 0.99  # "a policy that works": success rate at least this


def reliability(
    table: pd.DataFrame,
    selection: pd.DataFrame,
    group_by: Sequence[str] = (),
    threshold: float = RELIABLE,
) -> pd.DataFrame:
    """Per group and mode, how reliably the method gives a working policy (success >= threshold):
    runs whose selected policy works, runs that ever had one, runs whose final iteration's policy
    works (what a user gets without a selection), the share of iterations whose
    policy works (mean and std over runs), and at the last iteration the target mean, the
    policy value and their gap (the overestimation of bootstrapped targets, the running max's
    excess in max mode), the median action gap, and the mean seconds per iteration."""
    rows = []
    for _, combo, sub in _iter_series(selection, group_by):
        runs = table[table["run_id"].isin(sub["run_id"])]
        per_run = runs.groupby("run_id", sort=False)
        works = per_run["success_rate"].apply(
            lambda v: float((v.dropna() >= threshold).mean()) if v.notna().any() else np.nan
        )  # NaN for a run without a simulator (eval=none)
        last = runs.loc[per_run["iteration"].idxmax()]
        gap = last["target_mean"] - last["policy_value"]

        def ms(v: pd.Series) -> tuple[float, float]:
            return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")

        row = {**combo, "runs": len(sub)}
        row["selected_success_mean"], row["selected_success_std"] = ms(sub["selected_success"])
        known = sub["selected_success"].notna().any()
        row["selected_works"] = (
            int((sub["selected_success"] >= threshold).sum()) if known else np.nan
        )
        row["best_works"] = int((sub["best_success"] >= threshold).sum()) if known else np.nan
        # the final iteration's policy: what a user gets without any selection
        row["final_works"] = int((sub["final_success"] >= threshold).sum()) if known else np.nan
        row["iterations_working_mean"], row["iterations_working_std"] = ms(works)
        row["final_target_mean"], _ = ms(last["target_mean"])
        row["final_policy_value"], _ = ms(last["policy_value"])
        row["final_gap_mean"], row["final_gap_std"] = ms(gap)
        if "action_gap_median" in runs:
            row["action_gap_median"] = float(runs["action_gap_median"].median())
        if "time_iteration_s" in runs:
            row["seconds_per_iteration"] = float(runs["time_iteration_s"].mean())
        rows.append(row)
    return pd.DataFrame(rows)


MODEL_ONE_STEP = "model_val_nmse_"  # once per run: the one-step error over the change's variance
MODEL_KSTEP_RANDOM = "model_kstep_random_rmse_"  # once per run: K steps under random actions
MODEL_KSTEP_POLICY = "model_kstep_greedy_rmse_"  # per iteration: K steps under pi_i's actions


def model_quality(
    table: pd.DataFrame, selection: pd.DataFrame, group_by: Sequence[str] = ()
) -> pd.DataFrame:
    """Per group and mode, how good the learned model was (runs with ``dynamics=learned``; an
    empty frame when no run has the model's metrics): per state variable ``v``, the one-step
    normalised error ``model_val_nmse_<v>`` and the K-step error under random actions
    ``model_kstep_random_rmse_<v>`` (both logged once per run, at iteration 0) and under the
    selected policy's actions ``model_kstep_greedy_rmse_<v>`` (at the selected iteration), each
    the mean over runs; and the model's optimism about the policies it scores,
    ``policy_value - policy_value_true``: at the selected iteration (mean and std over runs), and
    its absolute value over every iteration (mean over runs of each run's mean)."""
    once = [c for c in table.columns if c.startswith((MODEL_ONE_STEP, MODEL_KSTEP_RANDOM))]
    if not once:
        return pd.DataFrame()
    greedy = [c for c in table.columns if c.startswith(MODEL_KSTEP_POLICY)]
    true = "policy_value_true" in table
    rows = []
    for _, combo, sub in _iter_series(selection, group_by):
        runs = table[table["run_id"].isin(sub["run_id"])]
        first = runs.loc[runs.groupby("run_id", sort=False)["iteration"].idxmin()]
        chosen = runs.merge(
            sub[["run_id", "selected_iteration"]].rename(
                columns={"selected_iteration": "iteration"}
            ),
            on=["run_id", "iteration"],
        )  # the selected iteration's row of each run
        row = {**combo, "runs": len(sub)}
        row.update({c: float(first[c].mean()) for c in once})
        row.update({f"selected_{c}": float(chosen[c].mean()) for c in greedy})
        if true:
            optimism = chosen["policy_value"] - chosen["policy_value_true"]
            row["selected_optimism_mean"] = float(optimism.mean())
            row["selected_optimism_std"] = (
                float(optimism.std(ddof=1)) if len(optimism) > 1 else float("nan")
            )
            each = (runs["policy_value"] - runs["policy_value_true"]).abs()
            row["abs_optimism_mean"] = float(each.groupby(runs["run_id"]).mean().mean())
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


# -- the peers beside the method ------------------------------------------------------------------
PEER_FINAL = "final checkpoint"
PEER_BEST = "best checkpoint in hindsight (upper bound)"
PEER_PICKED = "checkpoint picked by policy_value on qmax's model"
PEER_FQE_PICKED = "checkpoint picked by d3rlpy's FQE"
QMAX_FINAL = "final iteration"
QMAX_BEST = "best iteration in hindsight (upper bound)"


def peer_selection(peers: pd.DataFrame, group_by: Sequence[str] = ()) -> pd.DataFrame:
    """Per peer run (rows of :func:`qmax.analysis.store.peer_table`): its final checkpoint (the
    most gradient steps) and its best checkpoint in hindsight (the highest success rate, ties to
    the earliest: an upper bound, since no offline metric picks it), their success rates and
    mean episode lengths, the share of checkpoints whose policy works and the training seconds;
    where the offline judge scored the checkpoints (``policy_value`` on qmax's learned model,
    ``src/peers.py judge``), the checkpoint it picks (the highest ``policy_value``, ties to the
    earliest: qmax's own selection rule); where d3rlpy's FQE estimated them (``fqe_estimate``,
    ``src/peers.py fqe``), the checkpoint FQE picks by the same rule; and the rank correlation
    (Spearman) of each offline score with the success rate over the checkpoints (NaN without
    it)."""
    rows = []
    for run_id, run in peers.groupby("run_id", sort=False):
        run = run.sort_values("step")
        succ = run.dropna(subset=["success_rate"])
        final = run.iloc[-1]
        best = succ.loc[succ["success_rate"].idxmax()] if len(succ) else final
        first = run.iloc[0]

        def pick(col: str, succ=succ):
            """The checkpoint with the highest ``col`` (ties to the earliest), or None."""
            scored = succ.dropna(subset=[col]) if col in succ else succ.iloc[:0]
            return scored.loc[scored[col].idxmax()] if len(scored) else None

        def rank_r(col: str, succ=succ) -> float:
            j = succ.dropna(subset=[col]) if col in succ else succ.iloc[:0]
            if len(j) < 3 or j[col].nunique() < 2 or j["success_rate"].nunique() < 2:
                return np.nan
            return float(j[col].rank().corr(j["success_rate"].rank()))

        picked, fqe_picked = pick("policy_value"), pick("fqe_estimate")

        rows.append(
            {
                "run_id": run_id,
                "run_name": first["run_name"],
                "mode": first["mode"],
                "seed": first["seed"],
                "algorithm": first["algorithm"],
                **{k: first[k] for k in group_by},
                "checkpoints": len(run),
                "final_step": int(final["step"]),
                "final_success": float(final["success_rate"]),
                "final_mean_episode_length": float(final["mean_episode_length"]),
                "best_step": int(best["step"]),
                "best_success": float(best["success_rate"]),
                "best_mean_episode_length": float(best["mean_episode_length"]),
                "checkpoints_working": float((succ["success_rate"] >= RELIABLE).mean())
                if len(succ)
                else np.nan,
                "train_seconds": float(final["time_train_s"]),
                "picked_step": np.nan if picked is None else int(picked["step"]),
                "picked_success": np.nan if picked is None else float(picked["success_rate"]),
                "picked_mean_episode_length": np.nan
                if picked is None
                else float(picked["mean_episode_length"]),
                "rank_r_policy_value": rank_r("policy_value"),
                "rank_r_model_survival": rank_r("model_survival"),
                "fqe_picked_step": np.nan if fqe_picked is None else int(fqe_picked["step"]),
                "fqe_picked_success": np.nan
                if fqe_picked is None
                else float(fqe_picked["success_rate"]),
                "fqe_picked_mean_episode_length": np.nan
                if fqe_picked is None
                else float(fqe_picked["mean_episode_length"]),
                "rank_r_fqe": rank_r("fqe_estimate"),
            }
        )
    return pd.DataFrame(rows)


def comparison(
    table: pd.DataFrame,
    selection: pd.DataFrame,
    peers: pd.DataFrame,
    group_by: Sequence[str] = (),
    threshold: float = RELIABLE,
) -> pd.DataFrame:
    """The method and its peers in one table, one row per series and reported policy: for each
    qmax series its selected policy (by ``selection``'s metric), its final iteration and its best
    iteration in hindsight; for each peer (:func:`peer_selection`) its final checkpoint and its
    best checkpoint in hindsight. Columns: ``<group-by>, mode, reported, runs, success_mean,
    success_std, works`` (runs whose reported policy succeeds in at least ``threshold`` of the
    episodes), ``mean_episode_length`` (mean over runs), ``budget``."""

    def ms(v: pd.Series) -> tuple[float, float]:
        return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan")

    def row(combo, reported, success: pd.Series, length: pd.Series, budget: str) -> dict:
        mean, std = ms(success)
        works = int((success >= threshold).sum()) if success.notna().any() else np.nan
        return {**combo, "reported": reported, "runs": len(success), "success_mean": mean,
                "success_std": std, "works": works,
                "mean_episode_length": float(length.mean()), "budget": budget}  # fmt: skip

    length = table.set_index(["run_id", "iteration"])["mean_episode_length"]
    rows = []
    for _, combo, sub in _iter_series(selection, group_by):
        by = sub["selected_by"].iloc[0]
        iters = sorted({int(i) for i in sub["iterations"]})
        budget = " / ".join(str(i) for i in iters) + " iterations"
        for reported, col in ((f"selected by {by}", "selected"), (QMAX_FINAL, "final"),
                              (QMAX_BEST, "best")):  # fmt: skip
            lengths = pd.Series(
                [
                    length.get((r, int(i)), np.nan)
                    for r, i in zip(sub["run_id"], sub[f"{col}_iteration"], strict=True)
                ],
                dtype=float,
            )
            rows.append(row(combo, reported, sub[f"{col}_success"], lengths, budget))
    if len(peers):
        for _, combo, sub in _iter_series(peers, group_by):
            steps = sorted({int(s) for s in sub["final_step"]})
            budget = " / ".join(str(s) for s in steps) + " gradient steps"
            reported_cols = [(PEER_FINAL, "final"), (PEER_BEST, "best")]
            if sub["fqe_picked_success"].notna().all():  # every run estimated by d3rlpy's FQE
                reported_cols.insert(0, (PEER_FQE_PICKED, "fqe_picked"))
            if sub["picked_success"].notna().all():  # every run judged offline
                reported_cols.insert(0, (PEER_PICKED, "picked"))
            for reported, col in reported_cols:
                rows.append(
                    row(combo, reported, sub[f"{col}_success"],
                        sub[f"{col}_mean_episode_length"], budget)
                )  # fmt: skip
    cols = [*group_by, "mode", "reported", "runs", "success_mean", "success_std", "works",
            "mean_episode_length", "budget"]  # fmt: skip
    return pd.DataFrame(rows, columns=cols)
