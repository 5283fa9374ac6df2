"""The offline study's headline tables (docs/results/offline/, the README) from the analysis's CSVs.

    python docs/results/offline/table.py                 # every regime whose reports exist
    python docs/results/offline/table.py random=screen   # a regime read from another folder

Each data regime has two reports of `src/analyze.py` over its sweep folders: `<regime>/` (the
policy selected by `policy_value`) and `<regime>-survival/` (`--select-by model_survival`). The
first table: rows = methods (each qmax series with its selection rule and its final iteration;
each peer's final checkpoint and its best checkpoint in hindsight, an upper bound no offline user
has; the peers with d3rlpy's defaults, the checks of other settings are in the reports), columns
= regimes, cells = success mean ± std over seeds (runs whose policy works, success
>= 0.99, out of the runs). The second: the learned model of each regime (the ensemble is fitted
once per dataset, so its one-step and random-action errors are the regime's), and its optimism
`policy_value - policy_value_true` about the policy each qmax series selects.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REGIMES = ("random", "medium", "expert", "mixed")
WORKS = 0.99  # a policy that works: success >= 0.99
QMAX_ROWS = (  # row name, report folder suffix, selection.csv column
    ("selected by policy_value", "", "selected_success"),
    ("selected by model_survival", "-survival", "selected_success"),
    ("final iteration", "", "final_success"),
)
PEER_ROWS = (("final checkpoint", "final_success"),
             ("best checkpoint in hindsight (upper bound)", "best_success"))  # fmt: skip


def read(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.exists() else []


def num(v: str | None) -> float:
    return float(v) if v not in (None, "") else math.nan


def cell(values: list[float]) -> str:
    """``mean ± std (works / runs)`` of success rates (``-``: no runs)."""
    if not values:
        return "-"
    mean = sum(values) / len(values)
    spread = ""
    if len(values) > 1:
        spread = f" ± {math.sqrt(sum((v - mean) ** 2 for v in values) / (len(values) - 1)):.3f}"
    return f"{mean:.3f}{spread} ({sum(v >= WORKS for v in values)} / {len(values)})"


def series(r: dict) -> str:
    """A row's series: its mode, and its variant where the report has one (``--group-by
    variant``: the headline's mode=max and the distilled policy's are other series)."""
    variant = r.get("variant") or ""
    return r["mode"] if variant in ("", "None", "nan") else f"{r['mode']} ({variant})"


def default_peer(r: dict) -> str:
    """The mode tag of a peer trained with d3rlpy's defaults (``d3rlpy-<algorithm>``; a
    ``--variant`` run appends its name)."""
    return "d3rlpy-" + r["algorithm"].replace("_", "-")


def headline(folders: dict[str, Path]) -> list[str]:
    """Methods x regimes: the selected, final and peers' success (from each report's
    ``selection.csv`` and ``peers.csv``: one row per run)."""

    def report(reg: str, suffix: str, name: str) -> list[dict]:
        return read(folders[reg].parent / f"{folders[reg].name}{suffix}" / name)

    ours: list[str] = []
    peers: list[str] = []
    for reg in folders:
        for r in report(reg, "", "selection.csv"):
            ours += [series(r)] if series(r) not in ours else []
        for r in report(reg, "", "peers.csv"):
            if r["mode"] == default_peer(r):  # a check of other settings: its report lists it
                peers += [series(r)] if series(r) not in peers else []

    def values(rows: list[dict], name: str, column: str) -> list[float]:
        return [num(r[column]) for r in rows if series(r) == name]

    out = ["| method | " + " | ".join(folders) + " |", "|---|" + "---|" * len(folders)]
    for mode in ours:
        for reported, suffix, column in QMAX_ROWS:
            cells = [cell(values(report(reg, suffix, "selection.csv"), mode, column))
                     for reg in folders]  # fmt: skip
            if any(c != "-" for c in cells):
                out.append(f"| qmax {mode}, {reported} | " + " | ".join(cells) + " |")
    for mode in peers:
        for reported, column in PEER_ROWS:
            cells = [cell(values(report(reg, "", "peers.csv"), mode, column)) for reg in folders]
            out.append(f"| {mode}, {reported} | " + " | ".join(cells) + " |")
    return out


def model(folders: dict[str, Path]) -> list[str]:
    """Per regime: the model's one-step and random-action K-step errors, and its optimism."""
    out = [
        "| regime | one-step NMSE (largest variable) | open-loop RMSE of theta, random actions (`dynamics.error_horizon` steps) "
        "| optimism about the selected policy (by series) |",
        "|---|---|---|---|",
    ]
    for reg, folder in folders.items():
        rows = read(folder / "model_quality.csv")
        if not rows:
            continue
        first = rows[0]
        nmse = max(num(v) for k, v in first.items() if k.startswith("model_val_nmse_"))
        theta = num(first.get("model_kstep_random_rmse_theta"))
        opt = ", ".join(
            f"{series(r)} {num(r['selected_optimism_mean']):+.2f}"
            for r in rows if "selected_optimism_mean" in r
        )  # fmt: skip
        out.append(f"| {reg} | {nmse:.2g} | {theta:.2g} | {opt or 'n/a'} |")
    return out


def main(argv: list[str]) -> None:
    folders = {reg: HERE / reg for reg in REGIMES}
    for arg in argv:
        reg, _, name = arg.partition("=")
        folders[reg] = HERE / name
    folders = {reg: f for reg, f in folders.items() if (f / "selection.csv").exists()}
    if not folders:
        sys.exit(f"no regime's report under {HERE} yet (run src/analyze.py first)")
    print("\n".join(headline(folders)))
    print()
    print("\n".join(model(folders)))


if __name__ == "__main__":
    main(sys.argv[1:])
