"""The continuous study's tables from the committed reports: each qmax setting's works / runs per
problem, data and dynamics (selected and final iterations), and d3rlpy's peers' final and
best-in-hindsight checkpoints, so that a cell run in parts (or in stores since lost) is counted
once from what was committed.

    python docs/results/continuous/table.py            # prints the markdown tables

qmax: every ``docs/results/continuous/<report>/selection.csv`` (the analysis's per-run selection;
a run is its overrides less the seed, each (setting, selection rule, seed) counted once across
the reports). Where a report selected by another rule and its ``iterations.csv`` logs
``policy_value_select``, that rule's selection is read from it too (the highest value, ties to
the earliest iteration, as the analysis takes it).
Peers: every ``peers-*.txt`` (``peer_runs.py``'s output of a store; each (algorithm, data,
seed) once). Works: success >= 0.99. Seeds 0-4 and the held-out seeds (5 and above) are
counted apart, since the actor's design was chosen on seed 4.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORKS = 0.99
HELD_OUT = 5  # seeds from here on were not screened on


def overrides(run_name: str) -> dict[str, str]:
    """``a=1,b=x`` (a run's name: its sweep overrides) -> {a: 1, b: x}."""
    return dict(part.split("=", 1) for part in run_name.split(","))


def setting(o: dict[str, str]) -> str:
    """A run's qmax setting in words (its overrides less env, data, dynamics and seed)."""
    if "mode" in o:  # the paper's plain modes on the env's default dynamics (the equations)
        return f"plain {o['mode']}"
    name = "actor" if o.get("policy.actor") == "True" else "grid policy"
    if "policy.acting_states" in o:
        name += f" + acting states {o['policy.acting_states']}"
    return f"{o.get('experiment', 'defaults')}, {name}"


def dynamics(o: dict[str, str]) -> str:
    if "mode" in o or o.get("dynamics") == "equations":
        return "equations"
    return "learned"


def by_select_value(iterations: Path) -> list[dict[str, str]]:
    """Selection rows (run_name, seed, selected_by, selected and final success) of the runs of an
    ``iterations.csv`` that log ``policy_value_select``: the highest, ties to the earliest."""
    runs: dict[str, list[dict[str, str]]] = defaultdict(list)
    with iterations.open() as f:
        for row in csv.DictReader(f):
            if row.get("policy_value_select"):
                runs[row["run_name"]].append(row)
    out = []
    for name, rows in runs.items():
        rows.sort(key=lambda r: int(r["iteration"]))
        best = max(rows, key=lambda r: (float(r["policy_value_select"]), -int(r["iteration"])))
        out.append({
            "run_name": name, "seed": rows[0]["seed"], "selected_by": "policy_value_select",
            "selected_success": best["success_rate"], "final_success": rows[-1]["success_rate"],
        })  # fmt: skip
    return out


def selection_rows(report: Path) -> list[dict[str, str]]:
    """A report's selection rows, and those of ``policy_value_select`` from its iterations where
    it selected by another rule."""
    with (report / "selection.csv").open() as f:
        rows = list(csv.DictReader(f))
    rules = {r.get("selected_by", "policy_value") for r in rows}
    if "policy_value_select" not in rules and (report / "iterations.csv").exists():
        rows += by_select_value(report / "iterations.csv")
    return rows


def qmax_runs(root: Path = HERE) -> dict[tuple, dict[int, tuple[float, float]]]:
    """(env, data, dynamics, setting) -> {seed: (selected success, final success)}."""
    cells: dict[tuple, dict[int, tuple[float, float]]] = defaultdict(dict)
    for path in sorted(root.glob("*/selection.csv")):
        for row in selection_rows(path.parent):
            o = overrides(row["run_name"])
            name = setting(o)
            if row.get("selected_by", "policy_value") != "policy_value":
                name += f", selected by {row['selected_by']}"
            key = (o["env"], o["dataset"], dynamics(o), name)
            seed = int(row["seed"])
            runs = cells[key]
            if seed in runs:
                raise SystemExit(f"{path}: seed {seed} of {key} is in two reports")
            runs[seed] = (float(row["selected_success"]), float(row["final_success"]))
    return cells


def peer_runs(root: Path = HERE) -> dict[tuple, dict[int, tuple[float, float]]]:
    """(env, data, algorithm) -> {seed: (final success, best success)} from peers-*.txt."""
    cells: dict[tuple, dict[int, tuple[float, float]]] = defaultdict(dict)
    for path in sorted(root.glob("peers-*.txt")):
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if len(f) < 7:
                continue
            algo, env, data, seed, final, best = f[0], f[1], f[2], int(f[3]), f[5], f[6]
            key = (env, "random" if data == "random_policy" else data, algo)
            if seed in cells[key]:
                raise SystemExit(f"{path}: seed {seed} of {key} is in two files")
            cells[key][seed] = (float(final), float(best))
    return cells


def works(values: list[float]) -> int:
    return sum(v >= WORKS for v in values)


def split(runs: dict[int, tuple[float, float]]) -> list[tuple[str, list[tuple[float, float]]]]:
    """The runs as (seed range, their values), seeds 0-4 and the held-out ones apart."""
    out = []
    for name, keep in (("0-4", lambda s: s < HELD_OUT), ("held out", lambda s: s >= HELD_OUT)):
        seeds = sorted(s for s in runs if keep(s))
        if seeds:
            label = name if name == "0-4" and seeds == list(range(5)) else _seeds(seeds)
            out.append((label, [runs[s] for s in seeds]))
    return out


def _seeds(seeds: list[int]) -> str:
    if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 2:
        return f"{seeds[0]}-{seeds[-1]}"
    return ", ".join(map(str, seeds))


def qmax_table(cells) -> list[str]:
    lines = [
        "| problem | data | dynamics | qmax setting | seeds | selected works | final works |",
        "|---|---|---|---|---|---|---|",
    ]
    for (env, data, dyn, name), runs in sorted(cells.items()):
        for seeds, values in split(runs):
            sel = works([v[0] for v in values])
            fin = works([v[1] for v in values])
            n = len(values)
            lines.append(
                f"| {env} | {data} | {dyn} | {name} | {seeds} | {sel} / {n} | {fin} / {n} |"
            )
    return lines


def peer_table(cells) -> list[str]:
    lines = [
        "| problem | data | peer | seeds | final checkpoint works | best in hindsight works |",
        "|---|---|---|---|---|---|",
    ]
    for (env, data, algo), runs in sorted(cells.items()):
        for seeds, values in split(runs):
            n = len(values)
            fin, best = works([v[0] for v in values]), works([v[1] for v in values])
            lines.append(f"| {env} | {data} | {algo} | {seeds} | {fin} / {n} | {best} / {n} |")
    return lines


def main() -> None:
    print("\n".join(qmax_table(qmax_runs())))
    print()
    print("\n".join(peer_table(peer_runs())))


if __name__ == "__main__":
    main()
