"""The analysis's errors: every problem a person can fix raises an :class:`AnalysisError`
subclass whose message says what was searched, what was found and what to change."""

from __future__ import annotations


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
