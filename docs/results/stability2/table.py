"""The stability study's table (docs/studies/stability2.md) from the analysis reports' iterations.csv files.

    python docs/results/stability2/table.py

Per variant and mode: selected success (policy_value selection, ties to the earliest
iteration; mean ± sample std over seeds), runs whose selected policy works (success >= 0.99),
% of iterations that work (mean over runs), median action_gap_over_rmse and
target_greedy_agreement over all iterations, mean seconds per iteration. The paper variant's rows
come from the paper sweep on the same code (docs/results/paper-kernels), cut at 50 iterations to
compare with the 50-iteration variants, and whole (100 iterations). The last column selects by
the offline model_survival instead (under the true equations: success from the data's starts).
"""

import csv
import statistics as st
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent


def runs(path: Path, mode: str = "max", variant: str | None = None, cap: int | None = None):
    by_run: dict[str, list[dict]] = {}
    for r in csv.DictReader(path.open()):
        if r["mode"] != mode or (variant and r.get("variant") != variant):
            continue
        if cap is not None and int(r["iteration"]) >= cap:
            continue
        by_run.setdefault(r["run_id"], []).append(r)
    return [sorted(v, key=lambda r: int(r["iteration"])) for v in by_run.values()]


def row(name: str, rs: list[list[dict]]) -> str:
    def f(r, k):
        return float(r[k]) if r.get(k) not in (None, "") else None

    selected, by_survival = [], []
    for its in rs:
        best = max(its, key=lambda r: (f(r, "policy_value"), -int(r["iteration"])))
        selected.append(f(best, "success_rate"))
        best = max(its, key=lambda r: (f(r, "model_survival"), -int(r["iteration"])))
        by_survival.append(f(best, "success_rate"))
    working = [st.mean(f(r, "success_rate") >= 0.99 for r in its) for its in rs]
    every = [r for its in rs for r in its]
    gap = [f(r, "action_gap_over_rmse") for r in every if f(r, "action_gap_over_rmse") is not None]
    agree = [f(r, "target_greedy_agreement") for r in every if f(r, "target_greedy_agreement") is not None]
    secs = [f(r, "time_iteration_s") for r in every if f(r, "time_iteration_s") is not None]
    n_it = max(len(its) for its in rs)
    return (
        f"| {name} | {len(rs)} x {n_it} | {st.mean(selected):.3f} ± {st.stdev(selected):.3f} | "
        f"{sum(s >= 0.99 for s in selected)} / {len(rs)} | {100 * st.mean(working):.0f} % | "
        f"{st.median(gap):.2f} | {st.median(agree):.2f} | " if agree else
        f"| {name} | {len(rs)} x {n_it} | {st.mean(selected):.3f} ± {st.stdev(selected):.3f} | "
        f"{sum(s >= 0.99 for s in selected)} / {len(rs)} | {100 * st.mean(working):.0f} % | "
        f"{st.median(gap):.2f} | n/a | "
    ) + f"{st.mean(secs):.2f} | {st.mean(by_survival):.3f} ({sum(v >= 0.99 for v in by_survival)} / {len(rs)}) |"


def main() -> None:
    paper = RESULTS / "paper-kernels" / "iterations.csv"
    print("| variant | runs x iterations | selected success | selected works | iterations working "
          "| median action gap / RMSE | median target-greedy agreement | s / iteration "
          "| selected by model_survival: success (works) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(row("paper (first 50 iterations)", runs(paper, cap=50)))
    print(row("paper (100 iterations)", runs(paper)))
    print(row("baseline, paper (first 50 iterations)", runs(paper, mode="baseline", cap=50)))
    print(row("baseline, paper (100 iterations)", runs(paper, mode="baseline")))
    study = HERE / "iterations.csv"
    if study.exists():
        variants = sorted({r.get("variant") for r in csv.DictReader(study.open())} - {None, ""})
        for v in variants:
            for mode in ("max", "baseline"):
                rs = runs(study, mode=mode, variant=v)
                if rs:
                    print(row(v if mode == "max" else f"baseline, {v}", rs))


if __name__ == "__main__":
    main()
