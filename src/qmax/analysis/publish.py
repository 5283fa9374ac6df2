"""Logging a report back to MLflow as an *analysis run* (tag ``qmax.analysis=true``) in the
sweep's experiment, so the MLflow UI shows the figures next to the runs."""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from qmax.analysis.report import Report
from qmax.analysis.stats import series_label
from qmax.analysis.store import ANALYSIS_TAG, Selection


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


def analysis_experiment(experiment: str) -> str:
    """The MLflow experiment the analyses of ``experiment`` are logged to (so that their scalar
    summaries do not crowd the training runs' chart view)."""
    return f"{experiment}-analysis"


def log_report(selection: Selection, report: Report, run_name: str | None = None) -> str:
    """Log ``report`` as an analysis run in :func:`analysis_experiment` of the sweep's
    experiment; returns its run id.

    Tags: ``qmax.analysis=true``, ``sweep=<sweep>``, ``qmax.analysed_experiment`` (name and id)
    and the summary as the run's description; artifacts: every report file. The link back: the
    analysed experiment's tag ``qmax.analysis_experiment`` and every analysed run's tag
    ``qmax.last_analysis`` (this run's id). The runs loader never selects an analysis run.
    """
    from mlflow.tracking import MlflowClient

    from qmax.experiment.tracking import FINISHED, RunLog, connect

    client = MlflowClient(tracking_uri=selection.uri)
    target = analysis_experiment(selection.experiment)
    _, target_id = connect(selection.uri, target)
    name = run_name or f"analysis sweep={Path(selection.sweep).name}"
    tags = {
        ANALYSIS_TAG: "true",
        "sweep": selection.sweep,
        "qmax.analysed_experiment": selection.experiment,
        "qmax.analysed_experiment_id": selection.experiment_id,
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
    run_log = RunLog.create(client, target_id, name, tags, params)
    try:
        run_log.log_iteration(0, _summary_metrics(report.summary, selection.group_by))
        for path in report.files:
            run_log.log_file(path)
    except BaseException:
        run_log.end("FAILED")
        raise
    run_log.end(FINISHED)
    client.set_experiment_tag(selection.experiment_id, "qmax.analysis_experiment", target)
    for run in selection.runs:
        RunLog(client, run.info.run_id).set_tags({"qmax.last_analysis": run_log.run_id})
    return run_log.run_id
