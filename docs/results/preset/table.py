"""The preset's table: problems x data regimes, the preset's works / runs (selected and final
iterations) beside the best peer's final checkpoint, from the committed reports.

    python docs/results/preset/table.py            # prints the markdown table

qmax: docs/results/preset/<env>-<regime>/selection.csv (study.sh report). Peers: the same
folder's peers.csv where the peers were scored into this study's store, else the offline
study's reports of the same transitions (docs/results/offline/**/peers.csv: cart-pole's four
regimes and acrobot's random and expert data, seeds 0-4, each (mode, seed) once across its
parts). Works: success >= 0.99.
"""

from __future__ import annotations

import csv
from pathlib import Path

HERE = Path(__file__).resolve().parent
OFFLINE = HERE.parent / "offline"
WORKS = 0.99
FIVE = (
    "d3rlpy-dqn",
    "d3rlpy-double-dqn",
    "d3rlpy-discrete-cql",
    "d3rlpy-discrete-bcq",
    "d3rlpy-discrete-bc",
)  # d3rlpy's defaults (the offline study's variants left out)
CELLS = [
    ("cartpole", r) for r in ("random", "medium", "expert", "mixed")
] + [("acrobot", r) for r in ("random", "expert", "mixed")] + [
    ("mountaincar", r) for r in ("expert", "medium", "mixed")
] + [("lunarlander", r) for r in ("random", "medium", "expert", "mixed")]  # fmt: skip


def rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def offline_cell(folder: Path) -> tuple[str, str] | None:
    """The (env, regime) of an offline study report folder (``expert``, ``acrobot-random``, ..)."""
    name = folder.name
    if name.endswith("-survival") or name == "sizes":
        return None
    env, _, regime = name.rpartition("-")
    return (env or "cartpole", regime)


def peers_of(env: str, regime: str) -> dict[str, dict[str, float]]:
    """``{mode: {seed: final_success}}`` of the peers on this cell's transitions."""
    found: dict[str, dict[str, float]] = {}
    here = HERE / f"{env}-{regime}" / "peers.csv"
    paths = [here] if here.is_file() else [
        p for p in OFFLINE.glob("**/peers.csv") if offline_cell(p.parent) == (env, regime)
    ]  # fmt: skip
    for p in paths:
        for r in rows(p):
            if r["mode"] in FIVE:
                found.setdefault(r["mode"], {})[r["seed"]] = float(r["final_success"])
    return found


def count(values) -> tuple[int, int]:
    values = list(values)
    return sum(v >= WORKS for v in values), len(values)


def table() -> list[str]:
    out = [
        "| problem | data | preset, selected | preset, final | best peer, final checkpoint | peer seeds |",
        "|---|---|---|---|---|---|",
    ]
    for env, regime in CELLS:
        sel = HERE / f"{env}-{regime}" / "selection.csv"
        if sel.is_file():
            runs = rows(sel)
            s_w, n = count(float(r["selected_success"]) for r in runs)
            f_w, _ = count(float(r["final_success"]) for r in runs)
            preset = (f"**{s_w} / {n}**", f"{f_w} / {n}")
        else:
            preset = ("not run yet", "")
        peers = peers_of(env, regime)
        if peers:
            best = max(peers, key=lambda m: count(peers[m].values()))
            w, k = count(peers[best].values())
            tied = [m for m in peers if count(peers[m].values())[0] == w]
            names = ", ".join(m.removeprefix("d3rlpy-") for m in sorted(tied))
            peer = f"{w} / {k} ({names})" if w else f"0 / {k} (all {len(peers)})"
            seeds = ", ".join(sorted({s for m in peers.values() for s in m}))
        else:
            peer, seeds = "not run yet", ""
        out.append(f"| {env} | {regime} | {preset[0]} | {preset[1]} | {peer} | {seeds} |")
    return out


if __name__ == "__main__":
    print("\n".join(table()))
