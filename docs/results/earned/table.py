"""The earned-targets study's table (docs/studies/earned.md) from the analysis's iterations.csv.

    python docs/results/earned/table.py

Per variant and mode: the selected policy's success when each run's iteration is selected by
`policy_value` (horizon K = 500), by `policy_value_select` (horizon 5,000, the success
criterion's) and by `model_survival` (ties to the earliest iteration; mean over seeds and the runs
whose selected policy works, success >= 0.99), runs whose final iteration's policy works, the
share of iterations that work, the final gap target mean - policy value, the median agreement of
the acting policy with its targets' best action, and the mean seconds per iteration. The select
column names the discount of the runs' `policy_value_select` (the target rules: rollout.gamma 0.99;
the distilled policy's sweeps: eval.select_gamma=1, undiscounted). The final candidate's
100-iteration runs also get a row cut at 50 iterations, the screening length. Reference rows from earlier studies on the same seeds, cut at the same iteration count: the paper setting
(docs/results/paper-kernels) and all-action targets (docs/results/stability2, variant all); they
did not log `policy_value_select`.
"""

import csv
import statistics as st
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent
WORKS = 0.99


def runs(path: Path, mode: str, variant: str | None, seeds: set[int] | None, cap: int | None):
    by_run: dict[str, list[dict]] = {}
    for r in csv.DictReader(path.open()):
        if r["mode"] != mode or (variant is not None and r.get("variant") != variant):
            continue
        if seeds is not None and int(r["seed"]) not in seeds:
            continue
        if cap is not None and int(r["iteration"]) >= cap:
            continue
        by_run.setdefault(r["run_id"], []).append(r)
    return [sorted(v, key=lambda r: int(r["iteration"])) for v in by_run.values()]


def f(r: dict, k: str) -> float | None:
    return float(r[k]) if r.get(k) not in (None, "") else None


def selected(its: list[dict], by: str) -> float | None:
    if any(f(r, by) is None for r in its):
        return None
    best = max(its, key=lambda r: (f(r, by), -int(r["iteration"])))  # ties: the earliest
    return f(best, "success_rate")


def cell(values: list[float | None], note: str = "") -> str:
    if any(v is None for v in values):
        return "n/a"
    return f"{st.mean(values):.3f} ({sum(v >= WORKS for v in values)} / {len(values)}{note})"


def row(name: str, rs: list[list[dict]], gamma: str | None = None) -> str:
    every = [r for its in rs for r in its]
    final = [f(its[-1], "success_rate") for its in rs]
    working = [st.mean(f(r, "success_rate") >= WORKS for r in its) for its in rs]
    gap = [f(its[-1], "target_mean") - f(its[-1], "policy_value") for its in rs]
    agree_key = (
        "policy_target_agreement"
        if f(every[0], "distill_epochs") is not None
        else ("target_greedy_agreement")
    )
    agree = [f(r, agree_key) for r in every if f(r, agree_key) is not None]
    secs = [f(r, "time_iteration_s") for r in every]
    n_it = max(len(its) for its in rs)
    return (
        f"| {name} | {len(rs)} x {n_it} | "
        + " | ".join(cell([selected(its, by) for its in rs], note)
                     for by, note in (("policy_value", ""),
                                      ("policy_value_select", f"; gamma {gamma}" if gamma else ""),
                                      ("model_survival", "")))
        + f" | {sum(v >= WORKS for v in final)} / {len(rs)} | {100 * st.mean(working):.0f} % | "
        f"{st.mean(gap):.2f} ± {st.stdev(gap):.2f} | "
        f"{f'{st.median(agree):.2f}' if agree else 'n/a'} | {st.mean(secs):.2f} |"
    )  # fmt: skip


# the study's analysis reports
REPORTS = ("screen", "policy", "compare", "final")


def select_gamma(variant: str) -> str:
    """The discount of the variant's policy_value_select (study.sh: the distilled policy's sweeps
    set eval.select_gamma=1; the target rules ran at rollout.gamma 0.99)."""
    return "1" if "distill" in variant else "0.99"


CUTS = (50,)  # the final (100-iteration) runs also cut at the screening length


def main() -> None:
    studies = [p for p in (HERE / name / "iterations.csv" for name in REPORTS) if p.exists()]
    lengths = sorted({max(int(r["iteration"]) for r in csv.DictReader(p.open())) + 1
                      for p in studies})  # fmt: skip
    seed_sets = sorted({frozenset(int(r["seed"]) for r in csv.DictReader(p.open()))
                        for p in studies}, key=len)  # fmt: skip
    print(
        "| variant | runs x iterations | selected by policy_value: success (works) "
        "| by policy_value_select (horizon 5,000; gamma) | by model_survival | final works "
        "| iterations working | final gap | agreement | s / iteration |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    paper = RESULTS / "paper-kernels" / "iterations.csv"
    stab = RESULTS / "stability2" / "iterations.csv"
    for cap in lengths:
        for seeds in seed_sets:
            on = f"seeds {min(seeds)}-{max(seeds)}, first {cap}"
            print(row(f"paper (pointwise; earlier draw, {on})",
                      runs(paper, "max", None, seeds, cap)))  # fmt: skip
            print(row(f"baseline, paper (earlier draw, {on})",
                      runs(paper, "baseline", None, seeds, cap)))  # fmt: skip
            all_action = runs(stab, "max", "all", seeds, cap)
            if all_action and len(all_action[0]) == cap:  # stability2 ran 50 iterations
                print(row(f"all-action targets (stability2, {on})", all_action))
    for path in studies:
        names = {r["variant"] for r in csv.DictReader(path.open())}
        for v in sorted(names, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER)):
            for mode in ("max", "baseline"):
                rs = runs(path, mode, v, None, None)
                if not rs:
                    continue
                name = v if mode == "max" else f"baseline, {v.removeprefix('baseline_')}"
                n_it = max(len(its) for its in rs)
                for cap in (c for c in CUTS if c < n_it):
                    print(row(f"{name} (first {cap})", runs(path, mode, v, None, cap),
                              select_gamma(v)))  # fmt: skip
                print(row(name, rs, select_gamma(v)))


ORDER = ["pointwise", "window", "decayed", "decayed_50", "best_policy", "distill", "distill_levers", "distill_100",
         "baseline_distill"]  # fmt: skip

if __name__ == "__main__":
    main()
