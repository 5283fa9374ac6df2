"""Analysis of a sweep, read from the MLflow store only: Figure 1, Figure 2, correlations and
policy selection, written as a report folder and logged back to MLflow as an *analysis run*.

The one MLflow reader of the project. It never looks at a run's memory or output folder: every
number comes from the tracking store (metric histories with ``step = iteration``, the probe
artifacts ``probe/grid.npz`` and ``probe/probe_iter_NNN.npz``). The layers, one module each:

* reading (:mod:`~qmax.analysis.store`): :func:`open_store`, :func:`select_runs` (a sweep, tag
  filters, the settings check), :func:`iteration_table` (one row per run and iteration),
  :func:`load_probe`; :func:`load_runs` does the first three in one call;
* pure statistics on that table (:mod:`~qmax.analysis.stats`, no MLflow): :func:`correlations`,
  :func:`select_policies`, :func:`selection_summary`, :func:`convergence`; the peers (other
  libraries on the same data, :mod:`qmax.interop.peers`: :func:`peer_runs`, :func:`peer_table`) beside
  the runs: :func:`peer_selection`, :func:`comparison`;
* one function per figure (:mod:`~qmax.analysis.figures`): :func:`figure_probe` (Figure 1),
  :func:`figure_targets_success` (Figure 2); both return a ``matplotlib.figure.Figure`` drawn on
  the Agg canvas (no pyplot, no global backend change);
* :func:`write_report` (:mod:`~qmax.analysis.report`) and :func:`log_report`
  (:mod:`~qmax.analysis.publish`: the analysis run, tag ``qmax.analysis=true``).

Every problem a person can fix raises an :class:`AnalysisError` subclass
(:mod:`~qmax.analysis.errors`) whose message says what was searched, what was found and what to
change.

Everything is re-exported here: ``from qmax import analysis; analysis.select_runs(...)``.
"""

from qmax.analysis.errors import (
    AnalysisError,
    MissingArtifactError,
    MissingMetricError,
    MixedSettingsError,
    NoRunsError,
    StoreError,
)
from qmax.analysis.figures import (
    DPI,
    figure_probe,
    figure_targets_success,
    save_figure,
    series_styles,
)
from qmax.analysis.publish import analysis_experiment, log_report
from qmax.analysis.report import QUOTED_PARAMS, Report, summary_markdown, write_report
from qmax.analysis.stats import (
    MODE_ORDER,
    PEER_BEST,
    PEER_FINAL,
    PEER_FQE_PICKED,
    PEER_PICKED,
    QMAX_BEST,
    QMAX_FINAL,
    RELIABLE,
    SELECT_BY,
    SELECTED_WITHIN,
    SETTLE_RTOL,
    comparison,
    convergence,
    correlations,
    model_quality,
    pearson,
    peer_selection,
    probe_iterations,
    reliability,
    select_policies,
    selection_summary,
    series_label,
    settle_iteration,
    spearman,
)
from qmax.analysis.store import (
    ANALYSIS_TAG,
    IGNORED_PARAMS,
    METRIC_ORDER,
    PROBE_FALLBACK_ACTION_NAMES,
    PROBE_FALLBACK_LABEL,
    PROBE_FALLBACK_VARIABLE,
    PROJECT_ROOT,
    REQUIRED_METRICS,
    RUN_COLUMNS,
    Peers,
    ProbeGrid,
    ProbeRow,
    Selection,
    check_settings,
    default_uri,
    experiment_id,
    is_analysis,
    is_peer,
    iteration_table,
    latest_sweep,
    list_sweeps,
    load_probe,
    load_runs,
    open_store,
    parse_filters,
    peer_runs,
    peer_table,
    probe_rows,
    select_runs,
)

__all__ = [
    # errors
    "AnalysisError",
    "MissingArtifactError",
    "MissingMetricError",
    "MixedSettingsError",
    "NoRunsError",
    "StoreError",
    # store
    "ANALYSIS_TAG",
    "IGNORED_PARAMS",
    "METRIC_ORDER",
    "PROBE_FALLBACK_ACTION_NAMES",
    "PROBE_FALLBACK_LABEL",
    "PROBE_FALLBACK_VARIABLE",
    "PROJECT_ROOT",
    "REQUIRED_METRICS",
    "RUN_COLUMNS",
    "ProbeGrid",
    "ProbeRow",
    "Selection",
    "check_settings",
    "default_uri",
    "experiment_id",
    "is_analysis",
    "is_peer",
    "Peers",
    "peer_runs",
    "peer_table",
    "iteration_table",
    "latest_sweep",
    "list_sweeps",
    "load_probe",
    "load_runs",
    "open_store",
    "parse_filters",
    "probe_rows",
    "select_runs",
    # stats
    "MODE_ORDER",
    "SELECTED_WITHIN",
    "SETTLE_RTOL",
    "comparison",
    "convergence",
    "peer_selection",
    "PEER_BEST",
    "PEER_FQE_PICKED",
    "PEER_PICKED",
    "PEER_FINAL",
    "QMAX_BEST",
    "QMAX_FINAL",
    "correlations",
    "pearson",
    "probe_iterations",
    "select_policies",
    "selection_summary",
    "model_quality",
    "reliability",
    "RELIABLE",
    "SELECT_BY",
    "series_label",
    "settle_iteration",
    "spearman",
    # figures
    "DPI",
    "figure_probe",
    "figure_targets_success",
    "analysis_experiment",
    "save_figure",
    "series_styles",
    # report and publish
    "QUOTED_PARAMS",
    "Report",
    "log_report",
    "summary_markdown",
    "write_report",
]
