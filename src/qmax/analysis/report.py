"""The report folder: :func:`write_report` builds every table and figure of a selection and
writes them (figures as PNG and PDF, CSV tables, ``selection.json``, ``summary.md``);
:func:`summary_markdown` puts the numbers in sentences."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from qmax.analysis.figures import figure_probe, figure_targets_success, save_figure
from qmax.analysis.stats import (
    MODEL_KSTEP_POLICY,
    MODEL_KSTEP_RANDOM,
    MODEL_ONE_STEP,
    PEER_BEST,
    PEER_FQE_PICKED,
    PEER_PICKED,
    QMAX_BEST,
    RELIABLE,
    SELECTED_WITHIN,
    SETTLE_RTOL,
    _iter_series,
    _seed_list,
    comparison,
    convergence,
    correlations,
    model_quality,
    peer_selection,
    performance_metric,
    reliability,
    select_policies,
    selection_summary,
)
from qmax.analysis.store import (
    Peers,
    ProbeRow,
    Selection,
    iteration_table,
    peer_runs,
    peer_table,
    probe_rows,
)
from qmax.choices import PROJECT_ROOT, SELECT_BY

# What each selection rule (qmax.choices.SELECT_BY, analyze.py --select-by) ranks, in the summary
SELECTION_MEANING = {
    "policy_value": "the model-based value of π_i on the dataset's states",
    "model_survival": "the share of the dataset's episode starts from which π_i succeeds on "
    "the rollout model",
    "policy_value_select": "the model-based value of π_i from the dataset's episode starts at "
    "the selection's own horizon and discount, `eval.select_horizon` and `eval.select_gamma`",
}
if tuple(SELECTION_MEANING) != SELECT_BY:
    raise ImportError("qmax.analysis.report.SELECTION_MEANING and qmax.choices.SELECT_BY disagree")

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
    peers: pd.DataFrame | None = None  # per peer run: final and best checkpoint (peers.csv)
    comparison: pd.DataFrame | None = None  # qmax and the peers in one table (comparison.csv)
    peers_elsewhere: int = 0  # peers of the experiment on other data or evaluations (not listed)
    model_quality: pd.DataFrame | None = None  # a learned model's errors (model_quality.csv)


def display_path(path: str, root: Path = PROJECT_ROOT) -> str:
    """A folder or file as a report names it: relative to the project root when it is inside
    it, else ``…/<name>`` (a report never carries an absolute local path); relative paths and
    ``A + B`` lists (several sweeps) are handled part by part."""
    parts = []
    for part in str(path).split(" + "):
        p = Path(part)
        if p.is_absolute():
            try:
                part = p.resolve().relative_to(root.resolve()).as_posix() or "."
            except ValueError:
                part = f"…/{p.name}"
        parts.append(part)
    return " + ".join(parts)


def display_uri(uri: str, root: Path = PROJECT_ROOT) -> str:
    """A tracking URI as a report names it: a local store (``sqlite:///``, ``file:``, a plain
    folder) by its path relative to the project root (see :func:`display_path`); a server's
    address as it is."""
    for scheme in ("sqlite:///", "file://", "file:"):
        if uri.startswith(scheme):
            return scheme + display_path(uri.removeprefix(scheme), root)
    if "://" not in uri:
        return display_path(uri, root)
    return uri


def _pm(mean: float, std: float, digits: int = 3) -> str:
    if np.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f}" if np.isnan(std) else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _count(v: Any) -> str:
    """A count, or n/a where it is undefined (NaN: no success rates)."""
    return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else str(int(v))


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
    lines = [f"# Analysis of sweep `{display_path(selection.sweep)}`", ""]
    per_series = [
        f"{label}: seeds {_seed_list(sub['seed'])}, iterations "
        f"{int(sub['iteration'].min())}..{int(sub['iteration'].max())}"
        for label, _, sub in _iter_series(table, gb)
    ]
    status = "all statuses" if selection.include_unfinished else "FINISHED"
    lines += [
        f"- Store: `{display_uri(selection.uri)}`, experiment `{selection.experiment}`.",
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

    y_name = "Success rate" if performance_metric(table) == "success_rate" else "Model survival"
    simulated = y_name == "Success rate"
    if not simulated:
        lines.append(
            "- **No simulator** (`eval=none`): no success rates. The selection below reports "
            "none; Figure 2 and the correlations use `model_survival` (the greedy policy on the "
            "rollout model from the data's episode starts) in their place."
        )
    by = sel["selected_by"].iloc[0] if len(sel) else "policy_value"
    meaning = SELECTION_MEANING[by]
    lines += ["", f"## Policy selection (by `{by}`)", ""]
    lines.append(
        f"For each run the selected policy is the iteration with the highest `{by}` ({meaning}; "
        "ties go to the earliest iteration). "
        f"'Within' counts runs whose selected policy's success rate is within {SELECTED_WITHIN} "
        "of the run's best iteration. Mean ± sample standard deviation (ddof=1) over runs."
    )
    lines.append("")
    for label, _, sub in _iter_series(summ, gb):
        row = sub.iloc[0]

        def pm(col: str, row=row) -> str:
            return _pm(row[f"{col}_mean"], row[f"{col}_std"])

        if not simulated:
            lines.append(
                f"- **{label}** ({_plural(row['runs'], 'run')}, seeds {row['seeds']}): no "
                "success rates (no simulator); the selected iterations are in the table below."
            )
            continue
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

    rel = report_data["reliability"]
    lines += ["", f"## Reliability (a policy that works: success >= {RELIABLE})", ""]
    lines.append(
        "Per series: runs whose selected policy works, runs that ever had one and runs whose "
        "final iteration's policy works (of all runs), "
        "the share of iterations whose policy works (mean ± std over runs), the final gap "
        "target mean - policy value (mean ± std), the median action gap (the two largest "
        "Q-values' difference on the dataset's states, over all iterations) and the mean "
        "seconds per iteration."
    )
    lines.append("")
    rel_rows = []
    for label, _combo, sub in _iter_series(rel, gb):
        r = sub.iloc[0]
        rel_rows.append(
            {
                "series": label,
                "selected success": _pm(r["selected_success_mean"], r["selected_success_std"]),
                "selected works": f"{_count(r['selected_works'])} / {r['runs']}",
                "ever works": f"{_count(r['best_works'])} / {r['runs']}",
                "final works": f"{_count(r['final_works'])} / {r['runs']}",
                "iterations working": _pm(
                    100 * r["iterations_working_mean"], 100 * r["iterations_working_std"], 0
                ).replace(" ±", " % ±")
                + " %",
                "final gap": _pm(r["final_gap_mean"], r["final_gap_std"], 2),
                "action gap": f"{r.get('action_gap_median', float('nan')):.3g}",
                "s / iteration": f"{r.get('seconds_per_iteration', float('nan')):.2f}",
            }
        )
    lines.append(_md_table(pd.DataFrame(rel_rows)))
    lines += _peers_section(report_data, gb)
    lines += _model_section(report_data, selection, gb)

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
        f"{y_name} against each quantity, one point per iteration and run; Pearson r on the "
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


def _per_variable(row: dict, prefix: str) -> str:
    """``name value`` of every state variable's ``prefix<name>`` entry of ``row``."""
    cells = [(k.removeprefix(prefix), v) for k, v in row.items() if k.startswith(prefix)]
    return ", ".join(f"{name} {v:.2g}" for name, v in cells if not np.isnan(v)) or "n/a"


def _model_section(report_data: dict, selection: Selection, gb: list[str]) -> list[str]:
    """summary.md's table of the learned model's errors and optimism (none without a learned
    model's metrics)."""
    quality: pd.DataFrame | None = report_data.get("model_quality")
    if quality is None or quality.empty:
        return []
    k = selection.shared_params.get("dynamics.error_horizon", "K")
    lines = ["", "## The learned model: its errors and its optimism", ""]
    lines.append(
        "Per series, the mean over runs of the ensemble mean's errors, per state variable: the "
        "one-step error over the variance of the state change on held-out transitions (NMSE), "
        f"and the open-loop {k}-step RMSE against the true equations under random actions and "
        "under the selected policy's actions. Optimism: `policy_value - policy_value_true`, the "
        "learned model's value of a policy minus the true equations' over the same states and "
        "horizon; at the selected iteration (mean ± std over runs) and its absolute value over "
        "every iteration. The true equations only score here: no selection uses them."
    )
    lines.append("")
    rows = []
    for label, _combo, sub in _iter_series(quality, gb):
        r = sub.iloc[0].to_dict()  # one row per series
        rows.append(
            {
                "series": label,
                "runs": r["runs"],
                "one-step NMSE": _per_variable(r, MODEL_ONE_STEP),
                f"{k}-step RMSE, random actions": _per_variable(r, MODEL_KSTEP_RANDOM),
                f"{k}-step RMSE, selected policy": _per_variable(
                    r, f"selected_{MODEL_KSTEP_POLICY}"
                ),
                "optimism, selected": _pm(
                    r.get("selected_optimism_mean", np.nan),
                    r.get("selected_optimism_std", np.nan),
                    2,
                ),
                "mean abs optimism": f"{r.get('abs_optimism_mean', np.nan):.2f}",
            }
        )
    lines.append(_md_table(pd.DataFrame(rows)))
    return lines


def _peers_section(report_data: dict, gb: list[str]) -> list[str]:
    """summary.md's table of the method beside its peers (none without peer runs)."""
    comp: pd.DataFrame | None = report_data.get("comparison")
    peers: pd.DataFrame | None = report_data.get("peers")
    if comp is None or peers is None or peers.empty:
        return []
    lines = ["", "## Reliability beside the peers (other libraries on the same transitions)", ""]
    lines.append(
        "The peers (`python src/peers.py`) trained on exactly these runs' transitions and were "
        "scored by the same evaluator (start states, steps, success criterion). A peer has no "
        "offline selection metric: its final checkpoint is what a user gets; its best checkpoint "
        f"and the method's best iteration are chosen by the success rate itself ('{PEER_BEST}', "
        f"'{QMAX_BEST}'), which no offline user can do; where the peers' checkpoints were "
        "judged offline (`python src/peers.py judge`), the one with the highest `policy_value` "
        f"on qmax's learned model is reported too ('{PEER_PICKED}'); where d3rlpy's fitted Q "
        "evaluation estimated them (`python src/peers.py fqe`), the one with the highest "
        f"estimate ('{PEER_FQE_PICKED}'); and per run the rank "
        "correlation of each offline score with the success rate over the checkpoints. "
        "Works: runs whose reported policy "
        f"succeeds in at least {RELIABLE} of the episodes. Mean ± sample std (ddof=1) over runs "
        "(seeds)."
    )
    lines.append("")
    rows = []
    for _, combo, sub in _iter_series(comp, gb):
        for r in sub.to_dict("records"):
            rows.append(
                {
                    "series": combo["mode"]
                    if not gb
                    else ", ".join([combo["mode"], *(f"{k}={combo[k]}" for k in gb)]),
                    "reported policy": r["reported"],
                    "success": _pm(r["success_mean"], r["success_std"]),
                    "works": f"{_count(r['works'])} / {r['runs']}",
                    "mean length": f"{r['mean_episode_length']:.1f}",
                    "budget": r["budget"],
                }
            )
    lines.append(_md_table(pd.DataFrame(rows)))
    lines += ["", "Peers per run:", ""]
    cols = [*gb, "mode", "seed", "final_step", "final_success", "best_step", "best_success",
            "final_mean_episode_length", "train_seconds"]  # fmt: skip
    if peers["picked_success"].notna().any():  # judged offline (src/peers.py judge)
        cols += ["picked_step", "picked_success", "rank_r_policy_value", "rank_r_model_survival"]
    if peers["fqe_picked_success"].notna().any():  # d3rlpy's FQE (src/peers.py fqe)
        cols += ["fqe_picked_step", "fqe_picked_success", "rank_r_fqe"]
    lines.append(_md_table(peers[cols], floatfmt=".3f"))
    elsewhere = report_data.get("peers_elsewhere", 0)
    if elsewhere:
        lines += ["", f"({_plural(elsewhere, 'peer run')} of the experiment on other data or "
                  "with another evaluation: not listed.)"]  # fmt: skip
    return lines


def write_report(
    client,
    selection: Selection,
    out_dir: Path,
    *,
    seed: int | str | None = None,
    iterations: Sequence[int] | None = None,
    table: pd.DataFrame | None = None,
    select_by: str = "policy_value",
    peers: bool = True,
) -> Report:
    """Build every table and figure of ``selection`` and write them to ``out_dir``; the policy of
    each run is selected by the highest ``select_by`` (``policy_value``: the paper's). With
    ``peers``, the peer runs on the same data (:func:`qmax.analysis.store.peer_runs`) are listed
    beside the runs (``peers.csv``, ``comparison.csv``, a section of ``summary.md``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gb = list(selection.group_by)
    if table is None:
        table = iteration_table(client, selection)
    corr = correlations(table, y_metric=performance_metric(table), group_by=gb)
    sel = select_policies(table, group_by=gb, by=select_by)
    summ = selection_summary(sel, group_by=gb)
    rel = reliability(table, sel, group_by=gb)
    conv = convergence(table, group_by=gb)
    probe_seed, rows = probe_rows(client, selection, table, seed, iterations)
    found = peer_runs(client, selection) if peers else Peers(())
    peer_sel = peer_selection(peer_table(client, found, gb), gb) if found.runs else None
    comp = comparison(table, sel, peer_sel, gb) if peer_sel is not None else None
    quality = model_quality(table, sel, gb)

    files: list[Path] = []
    fig1 = figure_probe(rows, probe_seed)
    files += save_figure(fig1, out_dir, "figure1_probe_targets")
    fig2 = figure_targets_success(table, corr, gb)
    files += save_figure(fig2, out_dir, "figure2_targets_success")
    for name, df in (
        ("iterations.csv", table),
        ("selection.csv", sel),
        ("selection_summary.csv", summ),
        ("reliability.csv", rel),
        ("correlations.csv", corr),
        ("convergence.csv", conv),
        *((("peers.csv", peer_sel), ("comparison.csv", comp)) if comp is not None else ()),
        *((("model_quality.csv", quality),) if not quality.empty else ()),
    ):
        df.to_csv(out_dir / name, index=False)
        files.append(out_dir / name)
    meta = {
        "tracking_uri": display_uri(selection.uri),
        "experiment": selection.experiment,
        "sweep": display_path(selection.sweep),
        "filters": selection.filters,
        "group_by": gb,
        "select_by": select_by,
        "include_unfinished": selection.include_unfinished,
        "runs": [r.info.run_id for r in selection.runs],
        "figure1": {"seed": str(probe_seed), "rows": {r.label: sorted(r.targets) for r in rows}},
        "shared_params": selection.shared_params,
        "peers": [r.info.run_id for r in found.runs],
    }
    (out_dir / "selection.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    files.append(out_dir / "selection.json")
    files.append(out_dir / "summary.md")
    data = {"table": table, "correlations": corr, "selection": sel, "summary": summ,
            "reliability": rel, "convergence": conv, "files": [p.name for p in files],
            "peers": peer_sel, "comparison": comp, "peers_elsewhere": found.others,
            "model_quality": quality}  # fmt: skip
    (out_dir / "summary.md").write_text(summary_markdown(data, selection))
    return Report(
        out_dir, files, table, corr, sel, summ, conv, probe_seed, rows, peer_sel, comp,
        found.others, None if quality.empty else quality,
    )  # fmt: skip
