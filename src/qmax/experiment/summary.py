"""What a finished run found, in one line: the iteration that the offline selection keeps, its
``policy_value``, its success (or ``model_survival`` without a simulator), and the final
iteration's, so that nobody reads the last iteration's log line as the result. The same text,
with the UI address, is the run's description in the MLflow UI."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from qmax.experiment import tracking


@dataclass(frozen=True)
class Summary:
    selected: int  # the iteration with the highest policy_value (ties: the earliest)
    policy_value: float
    score_name: (
        str | None
    )  # success_rate, or model_survival where no simulator judges; None: neither
    selected_score: float
    final: int
    final_score: float

    def line(self) -> str:
        if self.score_name is None:  # neither a simulator nor model_survival judged the policies
            return (
                f"selected iteration {self.selected} (highest policy_value "
                f"{self.policy_value:.3f}); final iteration {self.final}"
            )
        what = "success" if self.score_name == "success_rate" else self.score_name
        return (
            f"selected iteration {self.selected} (highest policy_value {self.policy_value:.3f}): "
            f"{what} {self.selected_score:.3f}; final iteration {self.final}: "
            f"{what} {self.final_score:.3f}"
        )


def summarise(histories: Mapping[str, Mapping[int, float]]) -> Summary | None:
    """The selection of a run from its metric histories (``name -> {iteration: value}``): the
    iteration of the highest ``policy_value`` (the paper's rule; ties to the earliest, as the
    analysis picks), scored by ``success_rate`` where it was logged, else ``model_survival``
    (neither: unscored). None when the run logged no policy value."""
    values = {i: v for i, v in histories.get("policy_value", {}).items() if not math.isnan(v)}
    if not values:
        return None
    selected = min(values, key=lambda i: (-values[i], i))
    name = next((n for n in ("success_rate", "model_survival") if histories.get(n)), None)
    scores = histories.get(name, {}) if name else {}
    final = max(histories["policy_value"])
    return Summary(
        selected, values[selected], name, scores.get(selected, math.nan), final,
        scores.get(final, math.nan),
    )  # fmt: skip


def describe(run_log: tracking.RunLog, ui: str) -> str | None:
    """Read the run's histories back from the store, set its MLflow description (the tag
    ``mlflow.note.content``) and return the summary line (None: nothing to summarise)."""
    client = run_log.client
    histories = {
        name: {m.step: m.value for m in client.get_metric_history(run_log.run_id, name)}
        for name in ("policy_value", "success_rate", "model_survival")
    }
    summary = summarise(histories)
    if summary is None:
        return None
    note = (
        f"**{summary.line()}**\n\nThe offline selection keeps the iteration with the highest "
        "`policy_value` (the mean rollout value of its policy on the dataset's states; no "
        f"simulator needed). Analyse a sweep with `python src/analyze.py`.\n\n{ui}"
    )
    run_log.set_tags({"mlflow.note.content": note})
    return summary.line()
