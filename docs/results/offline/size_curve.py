"""The offline study's data-size curve: success against the number of logged transitions (random
cart-pole data), qmax against the peers, from the analysis's ``selection.csv`` and ``peers.csv``.

    python docs/results/offline/size_curve.py            # every part's sizes/ (and random/)
    python docs/results/offline/size_curve.py FOLDER     # one report folder only

A size report is one `src/analyze.py` run over the size sweep and the headline's sweep, grouped
by the data size (``--group-by dataset.size``, `study.sh report`), so that its
``selection.csv`` (one row per qmax run) and ``peers.csv`` (one row per peer run) carry each
run's ``dataset.size``. By default the curve takes the study's parts together (as `table.py`
does: this folder and every ``part*/``, each run once, a run in two parts agreeing): each part's
``sizes/`` report, and as the 20,000-row point the headline's runs from each part's ``random/``
report, the series and seeds that the size reports have at their other sizes (a store that lost
the headline's seeds 0-2 still has its 20,000-row point in the part that ran them). The curve
is written into the last part's ``sizes/``. Per method and data size: each qmax series' policy
selected by its report's metric and its final iteration, each peer's final checkpoint and its
best one in hindsight (an upper bound no offline user has). The figure draws every series that
has a point at two sizes or more: the success mean over seeds with the seeds' standard deviation
as a band, the rows on a log axis; ``size_curve.md`` is the same as a table (cells: mean ± std, runs
>= 0.99 out of the runs, and the budget: iterations or gradient steps).
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

from table import WORKS, merge, num, read, series  # this folder's headline tables

HERE = Path(__file__).resolve().parent
SIZE = "dataset.size"
HEADLINE_ROWS = 20_000  # the headline's data: the random regime's default size
QMAX = (("selected", "selected_success", "-"), ("final iteration", "final_success", ":"))
PEER = (("final checkpoint", "final_success", "-"),
        ("best checkpoint in hindsight (upper bound)", "best_success", "--"))  # fmt: skip
Curve = dict[int, list[tuple[float, str]]]  # size -> (success, budget) per run


def curves(selection: list[dict], peers: list[dict]) -> dict[tuple[str, str, str], Curve]:
    """``(method, reported, line style) -> {size: [(success, budget), ...]}``, for the series with
    a point at two sizes or more."""
    for rows, name in ((selection, "selection.csv"), (peers, "peers.csv")):
        if rows and SIZE not in rows[0]:
            sys.exit(f"{name} has no {SIZE} column: analyse with --group-by {SIZE}")
    out: dict[tuple[str, str, str], Curve] = {}
    for rows, reported, budget in (
        (selection, QMAX, lambda r: f"{r['iterations']} iterations"),
        (peers, PEER, lambda r: f"{r['final_step']} steps"),
    ):
        for r in rows:
            for label, column, style in reported:
                label = f"selected by {r['selected_by']}" if label == "selected" else label
                curve = out.setdefault((r["mode"], label, style), {})
                curve.setdefault(int(float(r[SIZE])), []).append((num(r[column]), budget(r)))
    return {k: dict(sorted(v.items())) for k, v in out.items() if len(v) >= 2}


def cell(runs: list[tuple[float, str]]) -> str:
    values = [v for v, _ in runs]
    mean = statistics.fmean(values)
    spread = f" ± {statistics.stdev(values):.3f}" if len(values) > 1 else ""
    budgets = " / ".join(sorted({b for _, b in runs}))
    return f"{mean:.3f}{spread} ({sum(v >= WORKS for v in values)} / {len(values)}; {budgets})"


def table(found: dict[tuple[str, str, str], Curve]) -> list[str]:
    sizes = sorted({s for curve in found.values() for s in curve})
    out = ["| method | " + " | ".join(f"{s:,} rows" for s in sizes) + " |",
           "|---|" + "---|" * len(sizes)]  # fmt: skip
    for (mode, reported, _), curve in found.items():
        cells = [cell(curve[s]) if s in curve else "-" for s in sizes]
        out.append(f"| {mode}, {reported} | " + " | ".join(cells) + " |")
    return out


def figure(found: dict[tuple[str, str, str], Curve]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours: dict[str, str] = {}
    for (mode, reported, style), curve in found.items():
        x = list(curve)
        y = [statistics.fmean(v for v, _ in runs) for runs in curve.values()]
        s = [statistics.stdev([v for v, _ in runs]) if len(runs) > 1 else 0.0
             for runs in curve.values()]  # fmt: skip
        colour = colours.setdefault(mode, f"C{len(colours)}")
        ax.plot(x, y, style, marker="o", color=colour, label=f"{mode}, {reported}")
        ax.fill_between(x, [max(0.0, a - b) for a, b in zip(y, s, strict=True)],
                        [min(1.0, a + b) for a, b in zip(y, s, strict=True)], color=colour,
                        alpha=0.12)  # fmt: skip
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("logged transitions (random policy)")
    ax.set_ylabel("success (1,000 episodes x 5,000 steps)")
    ax.set_title("Success against data size: mean over seeds ± std")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def rows_size(r: dict) -> int:
    return int(float(r[SIZE]))


def over_parts(parts: list[Path], name: str) -> list[dict]:
    """One report file (``selection.csv`` or ``peers.csv``) of the size curve over the parts:
    each part's ``sizes/`` rows, and the headline's (each part's ``random/``) as the
    20,000-row point of the series and seeds that the size reports have at their other sizes."""
    sources = []
    for part in parts:
        rows = read(part / "sizes" / name)
        if rows and SIZE not in rows[0]:
            sys.exit(
                f"{part / 'sizes' / name} has no {SIZE} column: analyse with --group-by {SIZE}"
            )
        sources.append(
            (str(part / "sizes" / name), [dict(r, **{SIZE: str(rows_size(r))}) for r in rows])
        )
    seeds: dict[str, set[str]] = {}
    for _, rows in sources:
        for r in rows:
            if rows_size(r) != HEADLINE_ROWS:
                seeds.setdefault(series(r), set()).add(r["seed"])
    for part in parts:
        headline = [dict(r, **{SIZE: str(HEADLINE_ROWS)}) for r in read(part / "random" / name)]
        sources.append((str(part / "random" / name), headline))
    rows = merge(sources).values()  # the 20k point: the series and seeds of the other sizes
    return [
        r for r in rows if rows_size(r) != HEADLINE_ROWS or r["seed"] in seeds.get(series(r), ())
    ]


def main(argv: list[str]) -> None:
    if argv:
        folder = Path(argv[0])
        selection, peers = read(folder / "selection.csv"), read(folder / "peers.csv")
    else:
        parts = [HERE, *sorted(HERE.glob("part*/"))]
        folder = next(
            (p / "sizes" for p in reversed(parts) if (p / "sizes").is_dir()), HERE / "sizes"
        )
        selection, peers = over_parts(parts, "selection.csv"), over_parts(parts, "peers.csv")
    if not selection:
        sys.exit(f"{folder}/selection.csv: not found (run `study.sh report`, or src/analyze.py "
                 f"with --group-by {SIZE}, first)")  # fmt: skip
    found = curves(selection, peers)
    if not found:
        sys.exit(f"{folder}: no method has runs at two data sizes yet")
    lines = table(found)
    (folder / "size_curve.md").write_text("\n".join(lines) + "\n")
    fig = figure(found)
    for ext in ("png", "pdf"):
        fig.savefig(folder / f"size_curve.{ext}", dpi=150)
    print("\n".join(lines))
    print(f"wrote {folder}/size_curve.{{md,png,pdf}}")


if __name__ == "__main__":
    main(sys.argv[1:])
