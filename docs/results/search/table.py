"""The search study's tables from its committed files: every trial of the journal (its values and
its objective, the highest ``policy_value_select``) beside the simulator's success of the
iteration that objective selects, from the trials' analysis report; and the held-out runs of the
preset and of the best trial, and the preset's run on the search's own seed, from their reports.

    python docs/results/search/table.py        # prints the markdown tables

The trials: ``trials.jsonl`` (Optuna's journal, ``study.sh copy``) and
``mountaincar-medium-trials/selection.csv`` (``study.sh report``), joined by the trial's MLflow
run. The held-out runs: ``heldout-<preset|best>-<rule>/selection.csv``; the preset on the search's run
seed 0: ``seed0-preset-<rule>/``. Works: success >= 0.99.
Also the rank correlation (Spearman) of the objective with the selected iteration's success over
the complete trials.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2] / "src"))
WORKS = 0.99
KEYS = ("optimizer.lr", "network.hidden", "fit.patience", "rollout.horizon", "network.average",
        "policy.patience")  # fmt: skip


def trials(journal: Path = HERE / "trials.jsonl"):
    import optuna

    from qmax.experiment.search import open_storage

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(
        study_name="mountaincar-medium", storage=open_storage(f"journal:{journal}")
    )
    return study.trials


def selection(report: Path) -> dict[str, dict[str, str]]:
    with (report / "selection.csv").open() as f:
        return {row["run_id"]: row for row in csv.DictReader(f)}


def highest_select_value(iterations: Path) -> dict[str, float]:
    """run id -> its highest ``policy_value_select`` (the search's objective)."""
    best: dict[str, float] = {}
    with iterations.open() as f:
        for row in csv.DictReader(f):
            if row.get("policy_value_select"):
                v = float(row["policy_value_select"])
                best[row["run_id"]] = max(v, best.get(row["run_id"], v))
    return best


def fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def trial_table() -> list[str]:
    runs = selection(HERE / "mountaincar-medium-trials")
    lines = [
        "| trial | " + " | ".join(KEYS) + " | objective | selected iteration | its success | final success |",
        "|---" * (len(KEYS) + 5) + "|",
    ]  # fmt: skip
    objective, success = [], []
    for t in trials():
        if t.state.name != "COMPLETE":
            continue
        run = runs.get(t.user_attrs.get("run_id", ""))
        values = " | ".join(fmt(t.params[k]) for k in KEYS)
        if run is None:
            lines.append(f"| {t.number} | {values} | {t.value:.1f} | not in the report | | |")
            continue
        objective.append(t.value)
        success.append(float(run["selected_success"]))
        lines.append(
            f"| {t.number} | {values} | {t.value:.1f} | {run['selected_iteration']} | "
            f"{float(run['selected_success']):.3f} | {float(run['final_success']):.3f} |"
        )
    if len(objective) > 2:
        from qmax.analysis.stats import spearman

        lines += ["", f"Spearman (objective, selected success) over {len(objective)} trials: "
                  f"{spearman(objective, success):+.3f}"]  # fmt: skip
    return lines


def heldout_table() -> list[str]:
    lines = ["| runs | selected by | seeds | selected success per run | works | final works | "
             "mean success | objective per run |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for cell in ("seed0-preset", "heldout-preset", "heldout-best", "heldout-best13"):
        for rule in ("policy_value", "policy_value_select"):
            report = HERE / f"{cell}-{rule}"
            if not (report / "selection.csv").exists():
                continue
            rows = sorted(selection(report).values(), key=lambda r: int(r["seed"]))
            sel = [float(r["selected_success"]) for r in rows]
            fin = [float(r["final_success"]) for r in rows]
            seeds = ", ".join(r["seed"] for r in rows)
            n = len(rows)
            objective = ""  # the search's objective, where the report selects by it
            if rule == "policy_value_select":
                best = highest_select_value(report / "iterations.csv")
                objective = ", ".join(f"{best[r['run_id']]:.1f}" for r in rows)
            lines.append(
                f"| {cell} | {rule} | {seeds} | {', '.join(f'{v:.3f}' for v in sel)} | "
                f"{sum(v >= WORKS for v in sel)} / {n} | {sum(v >= WORKS for v in fin)} / {n} | "
                f"{sum(sel) / n:.3f} | {objective} |"
            )
    return lines


def main() -> None:
    print("\n".join(trial_table()))
    print()
    print("\n".join(heldout_table()))


if __name__ == "__main__":
    main()
