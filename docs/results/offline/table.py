"""The offline study's headline tables (docs/results/offline/, the README) from the analysis's CSVs.

    python docs/results/offline/table.py                 # every regime whose reports exist
    python docs/results/offline/table.py random=other    # a regime read from another folder
    python docs/results/offline/table.py --part part2    # only the reports of one store

A study's reports come in **parts**, one per MLflow store the sweeps ran into: this folder's
`<regime>/` folders are part 1, and a study continued in a new store (a machine's store lost)
writes its reports into `part<N>/<regime>/` (`REPORTS=docs/results/offline/part<N>
study.sh report`). The tables take every part's rows together (by default this folder and each
`part*/` under it): a run that two parts hold (the same `run_name`) must have the same numbers
in both (the runs are bit-reproducible at one code version), else the table stops and names it.

Each data regime has two reports of `src/analyze.py` over its sweep folders: `<regime>/` (the
policy selected by `policy_value`) and `<regime>-survival/` (`--select-by model_survival`). The
first table: rows = methods (each qmax series with its selection rule and its final iteration;
each peer's final checkpoint and its best checkpoint in hindsight, an upper bound no offline user
has; the peers with d3rlpy's defaults, the checks of other settings are in the reports), columns
= regimes, cells = success mean ± std over seeds (runs whose policy works, success
>= 0.99, out of the runs). The second: the learned model of each regime (the ensemble is fitted
once per dataset, so its one-step and random-action errors are the regime's), and its optimism
`policy_value - policy_value_true` about the policy each qmax series selects. Acrobot's reports
(`acrobot-<regime>/`, its own experiment and success criterion) get the same two tables after
cart-pole's, once they exist.
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REGIMES = ("random", "medium", "expert", "mixed")
ACROBOT = {"random": "acrobot-random", "expert": "acrobot-expert"}  # regime -> report folder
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


def machine_dependent(column: str) -> bool:
    """A column that an identical rerun in another store may change: the MLflow run id, wall
    times, whether the model came from the data cache."""
    return column in ("run_id", "model_fit_s", "model_from_cache", "train_seconds") or (
        column.startswith("time_")
    )


def merged(paths: list[Path], *by: str) -> dict[tuple[str, ...], dict]:
    """The rows of one report file over the study's parts (`merge` of each path's rows)."""
    return merge([(str(path), read(path)) for path in paths], *by)


def merge(sources: list[tuple[str, list[dict]]], *by: str) -> dict[tuple[str, ...], dict]:
    """Rows from several reports (``(name, rows)`` pairs), each run (or each run's row ``by``
    columns such as the iteration) once, keyed by ``(run_name, series, *by)``: a row that two
    reports hold must agree on every column both have but the machine-dependent ones (an
    identical rerun in another store), else ``SystemExit`` naming the report, run and columns."""
    out: dict[tuple[str, ...], dict] = {}
    for name, rows in sources:
        for r in rows:
            key = (r["run_name"], series(r), *(r[k] for k in by))
            seen = out.setdefault(key, r)
            differ = [k for k in r if k in seen and not machine_dependent(k) and seen[k] != r[k]]
            if differ:
                sys.exit(
                    f"{name}: run {key[0]!r} ({key[1]}) differs from another part's in "
                    f"{', '.join(differ)}: the parts are not the same study"
                )
    return out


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


def headline(folders: dict[str, list[Path]]) -> list[str]:
    """Methods x regimes: the selected, final and peers' success (from each report's
    ``selection.csv`` and ``peers.csv``: one row per run, over the parts)."""

    reports: dict[tuple[str, str, str], list[dict]] = {}

    def report(reg: str, suffix: str, name: str) -> list[dict]:
        """One report file of a regime over the parts (read and checked once)."""
        if (reg, suffix, name) not in reports:
            paths = [f.parent / f"{f.name}{suffix}" / name for f in folders[reg]]
            reports[reg, suffix, name] = list(merged(paths).values())
        return reports[reg, suffix, name]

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


def model(folders: dict[str, list[Path]], angle: str = "theta") -> list[str]:
    """Per regime: the model's one-step and random-action K-step errors (the ensemble is fitted
    once per dataset: the first part's), and its optimism about the policy each qmax series
    selects (``policy_value_gap`` at each run's selected iteration, mean over the parts' runs).
    ``angle``: the state variable whose open-loop error the table shows (cart-pole's pole angle
    ``theta``, acrobot's first joint ``theta1``)."""
    out = [
        f"| regime | one-step NMSE (largest variable) | open-loop RMSE of {angle}, random actions (`dynamics.error_horizon` steps) "
        "| optimism about the selected policy (by series) |",
        "|---|---|---|---|",
    ]
    for reg, parts in folders.items():
        rows = next((rs for rs in (read(f / "model_quality.csv") for f in parts) if rs), [])
        if not rows:
            continue
        first = rows[0]
        nmse = max(num(v) for k, v in first.items() if k.startswith("model_val_nmse_"))
        theta = num(first.get(f"model_kstep_random_rmse_{angle}"))
        steps = merged([f / "iterations.csv" for f in parts], "iteration")
        gaps: dict[str, list[float]] = {}
        for r in merged([f / "selection.csv" for f in parts]).values():
            step = steps.get((r["run_name"], series(r), r["selected_iteration"]))
            if step and step.get("policy_value_gap") not in (None, ""):
                gaps.setdefault(series(r), []).append(num(step["policy_value_gap"]))
        opt = ", ".join(f"{name} {sum(g) / len(g):+.2f}" for name, g in gaps.items())
        out.append(f"| {reg} | {nmse:.2g} | {theta:.2g} | {opt or 'n/a'} |")
    return out


def parts_of(argv: list[str]) -> tuple[list[Path], list[str]]:
    """The ``--part DIR`` arguments (folders relative to this one; default: this folder and
    every ``part*/`` under it), and the rest."""
    parts, rest = [], []
    args = iter(argv)
    for arg in args:
        if arg == "--part":
            name = next(args, None)
            if not name:
                sys.exit("--part needs a report folder (e.g. --part part2)")
            part = HERE / name
            if not part.is_dir():
                sys.exit(f"--part {part.relative_to(HERE)}: no such report folder under {HERE}")
            parts.append(part)
        else:
            rest.append(arg)
    return parts or [HERE, *sorted(HERE.glob("part*/"))], rest


def main(argv: list[str]) -> None:
    parts, argv = parts_of(argv)
    names = {reg: reg for reg in REGIMES}
    for arg in argv:
        reg, _, name = arg.partition("=")
        names[reg] = name

    def found(names: dict[str, str]) -> dict[str, list[Path]]:
        """Each regime's report folder in every part that has it (regimes with none left out)."""
        folders = {reg: [p / name for p in parts if (p / name / "selection.csv").exists()]
                   for reg, name in names.items()}  # fmt: skip
        return {reg: fs for reg, fs in folders.items() if fs}

    folders, acrobot = found(names), found(ACROBOT)
    if not folders and not acrobot:
        sys.exit(f"no regime's report under {HERE} yet (run src/analyze.py first)")

    def tables(regimes: dict[str, list[Path]], angle: str) -> str:
        return "\n".join(headline(regimes)) + "\n\n" + "\n".join(model(regimes, angle))

    out = [tables(folders, "theta")] if folders else []
    if acrobot:  # its own tables: another environment and success criterion
        title = "Acrobot (experiment qmax-offline-acrobot):\n" if folders else ""
        out.append(title + tables(acrobot, "theta1"))
    print("\n\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1:])
