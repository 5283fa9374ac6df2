"""What a sweep prints when it ends: one line per run (its selected iteration, that iteration's
policy value and success), where the MLflow UI shows the runs, and the next command.

:class:`SweepSummary` is a Hydra callback (``hydra.callbacks`` in ``conf/config.yaml``): Hydra
calls :meth:`SweepSummary.on_multirun_end` in the launching process once every job has ended.
It reads the tracking store like the rest of the analysis (never writes) and never fails a sweep:
a store it cannot read gives a one-line note instead of the table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from qmax.analysis.store import _all_runs, _quote, is_analysis
from qmax.choices import PROJECT_ROOT
from qmax.experiment.tracking import also_sweep_tag, resolve_uri, ui_url


def sweep_runs(client, sweep: str) -> list:
    """The runs of ``sweep`` (its own, and those a relaunch skipped) in every active experiment."""
    experiments = [e.experiment_id for e in client.search_experiments()]
    quoted = _quote(sweep)
    if not experiments or quoted is None:
        return []
    runs = _all_runs(client, experiments, f"tags.sweep = {quoted}", ["attributes.start_time ASC"])
    key = also_sweep_tag(sweep)
    seen = {r.info.run_id for r in runs}
    runs += [
        r
        for r in _all_runs(client, experiments, f"tags.{key} = {quoted}")
        if r.info.run_id not in seen
    ]
    return [r for r in runs if not is_analysis(r)]


def sweep_table(client, runs: list, select_by: str = "policy_value") -> pd.DataFrame:
    """One row per run: name, status, the iteration with the highest ``select_by`` (the first of
    equals), its ``select_by`` value and its success rate (``model_survival`` without a
    simulator)."""
    rows = []
    for r in runs:
        history = {m.step: m.value for m in client.get_metric_history(r.info.run_id, select_by)}
        row: dict[str, Any] = {"run": r.info.run_name, "status": r.info.status}
        if history:
            best = max(sorted(history), key=lambda step: history[step])
            row.update({"selected": best, select_by: history[best]})
            for name in ("success_rate", "model_survival"):
                values = {m.step: m.value for m in client.get_metric_history(r.info.run_id, name)}
                if best in values:
                    row[name] = values[best]
                    break
        rows.append(row)
    return pd.DataFrame(rows)


def render(table: pd.DataFrame, sweep: str, url: str, experiment: str) -> str:
    """The table as text, then the UI's address and the analysis command."""
    counts = table["status"].value_counts().to_dict() if len(table) else {}
    head = f"sweep {sweep}: {len(table)} runs ({', '.join(f'{n} {s}' for s, n in counts.items())})"
    body = table.to_string(index=False, float_format=lambda v: f"{v:.3f}") if len(table) else ""
    return "\n".join(
        [
            head,
            body,
            f"the runs in the MLflow UI: {url}",
            f"next: python src/analyze.py --experiment {experiment} --sweep '{sweep}'",
        ]
    )


class SweepSummary:
    """A Hydra callback printing :func:`render` at the end of a multirun (the other callback
    methods do nothing; the class needs no Hydra import)."""

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        from mlflow.tracking import MlflowClient

        sweep = str(Path(config.hydra.sweep.dir).resolve())
        uri = resolve_uri(config.tracking.uri, PROJECT_ROOT)
        if uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).exists():
            return  # nothing ran (e.g. every job was refused before it reached the store)
        try:
            client = MlflowClient(tracking_uri=uri)
            runs = sweep_runs(client, sweep)
            if not runs:
                print(f"sweep {sweep}: no runs in {uri}")
                return
            experiment = client.get_experiment(runs[0].info.experiment_id)
            url = ui_url(uri, experiment.experiment_id)
            print(render(sweep_table(client, runs), sweep, url, experiment.name), flush=True)
        except Exception as err:  # the sweep's own outcome stands; the table is a courtesy
            print(f"sweep {sweep}: no summary ({type(err).__name__}: {err})")

    def on_run_start(self, config, **kwargs: Any) -> None: ...
    def on_run_end(self, config, **kwargs: Any) -> None: ...
    def on_multirun_start(self, config, **kwargs: Any) -> None: ...
    def on_job_start(self, config, **kwargs: Any) -> None: ...
    def on_job_end(self, config, job_return, **kwargs: Any) -> None: ...
    def on_compose_config(self, config, **kwargs: Any) -> None: ...
