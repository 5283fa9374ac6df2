"""The figures: one function per figure, each returning a ``matplotlib.figure.Figure`` drawn on
the Agg canvas (no pyplot, no global backend change). Figure 1: :func:`figure_probe`; Figure 2:
:func:`figure_targets_success`; :func:`save_figure` writes PNG and PDF."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from qmax.analysis.stats import (
    MODE_ORDER,
    _iter_series,
    _mode_rank,
    _sort_key_value,
    performance_metric,
)

if TYPE_CHECKING:
    from qmax.analysis.store import ProbeRow

# Okabe-Ito colours (colour-blind safe) + distinct markers and line styles (greyscale safe).
_COLOURS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")
_MARKERS = ("o", "s", "^", "D", "v", "P", "X")
_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 1)), (0, (3, 2, 1, 2, 1, 2)))
# Figure 1's actions, in probe order: black solid, orange dashed, sky blue dash-dot, ...
_ACTION_COLOURS = ("#000000", "#E69F00", "#56B4E9", "#009E73", "#CC79A7", "#0072B2", "#D55E00")
DPI = 150


def _new_figure(width: float, height: float):
    """A Figure on the Agg canvas (no pyplot state, the global backend is left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def series_styles(combos: Sequence[Mapping[str, Any]], group_by: Sequence[str] = ()) -> list[dict]:
    """A style per series (``{"mode": ..., <group-by>: ...}``), readable in greyscale too.

    Without groups a mode keeps one colour, marker and line style in every figure (baseline:
    blue circles, solid; max: vermillion squares, dashed; fqi: green triangles, dash-dot). With
    groups the marker still says the mode, the line style and the marker fill say the group.
    """
    groups = sorted(
        {tuple(c[k] for k in group_by) for c in combos},
        key=lambda g: tuple(_sort_key_value(v) for v in g),
    )
    modes = sorted({c["mode"] for c in combos}, key=lambda m: (_mode_rank(m), m))
    styles = []
    for j, combo in enumerate(combos):
        m = (
            MODE_ORDER.index(combo["mode"])
            if combo["mode"] in MODE_ORDER
            else modes.index(combo["mode"])
        )
        g = groups.index(tuple(combo[k] for k in group_by))
        c, ls, filled = (j, g, g % 2 == 1) if group_by else (m, m, m % 2 == 1)
        styles.append(
            {
                "color": _COLOURS[c % len(_COLOURS)],
                "marker": _MARKERS[m % len(_MARKERS)],
                "linestyle": _LINESTYLES[ls % len(_LINESTYLES)],
                "filled": filled,
            }
        )
    return styles


def _action_style(j: int) -> dict[str, Any]:
    """Figure 1's colour and line style of a probe's ``j``-th action: cycles of 7 colours and 7
    line styles, shifted by one style per round of colours, so the first 49 actions all differ
    in colour or style (and any two of the first 7 in both)."""
    n = len(_ACTION_COLOURS)
    return {
        "color": _ACTION_COLOURS[j % n],
        "linestyle": _LINESTYLES[(j + j // n) % len(_LINESTYLES)],
    }


def _action_label(action: int, name: str) -> str:
    return f"action {action} ({name})" if name else f"action {action}"


def figure_probe(rows: Sequence[ProbeRow], seed: int | str):
    """Figure 1: targets over the probe's swept state variable (the pole angle on cart-pole); one
    row per series, one column per chosen iteration, one line per action. All panels share both
    axes."""
    ncols = max(len(r.targets) for r in rows)
    nrows = len(rows)
    fig = _new_figure(3.0 * ncols + 0.6, 2.4 * nrows + 0.9)
    axes = fig.subplots(nrows, ncols, sharex=True, sharey=True, squeeze=False)
    legend: dict[str, Any] = {}  # label -> handle, over all panels (rows may differ in actions)
    for r, row in enumerate(rows):
        grid = row.grid
        for c in range(ncols):
            ax = axes[r][c]
            if c >= len(row.targets):
                ax.set_visible(False)
                continue
            it = sorted(row.targets)[c]
            y = row.targets[it]
            for j, (action, name) in enumerate(zip(grid.actions, grid.action_names, strict=True)):
                label = _action_label(action, name)
                (line,) = ax.plot(grid.values, y[j], linewidth=1.4, label=label, **_action_style(j))
                legend.setdefault(label, line)
            ax.set_title(f"{row.label}: iteration {it}", fontsize=9)
            ax.grid(True, alpha=0.3)
            if c == 0:
                ax.set_ylabel("target y (return)")
            if r == nrows - 1:
                ax.set_xlabel(grid.label)
    fig.legend(list(legend.values()), list(legend), loc="outside lower center",
               ncols=min(len(legend), 4), frameon=False)  # fmt: skip
    swept = ", ".join(dict.fromkeys(r.grid.variable for r in rows))
    fig.suptitle(
        f"Figure 1: Q-targets of the probe states ({swept} swept, other state variables fixed), "
        f"seed {seed}",
        fontsize=11,
    )
    return fig


def _corr_text(corr: pd.DataFrame, combo: Mapping[str, Any], x: str) -> str:
    if corr is None or corr.empty:
        return ""
    mask = np.logical_and.reduce([corr[k] == v for k, v in combo.items()] + [corr["x"] == x])
    hit = corr[mask]
    if hit.empty:
        return ""
    row = hit.iloc[0]

    def f(v: float) -> str:
        return "n/a" if np.isnan(v) else f"{v:+.2f}"

    return f" (r={f(row.pearson)}, ρ={f(row.spearman)}, n={row.n})"


def figure_targets_success(
    table: pd.DataFrame, corr: pd.DataFrame | None = None, group_by: Sequence[str] = ()
):
    """Figure 2: (a) target mean per iteration, mean over seeds with a min-max band; (b) success
    rate against validation fit error; (c) success rate against target mean and against policy
    value. One point per iteration and run in (b), (c); Pearson r and Spearman ρ in the legends,
    which sit under the panels (never on the data)."""
    from matplotlib.ticker import MaxNLocator

    y_name = performance_metric(table)  # model_survival when no run had a simulator
    y_label, y_axis = (
        ("success rate", "success rate (fraction of episodes)")
        if y_name == "success_rate"
        else ("model survival", "model survival (no simulator, eval=none)")
    )
    series = list(_iter_series(table, group_by))
    styles = series_styles([combo for _, combo, _ in series], group_by)
    legend_h = 0.04 + 0.07 * (len(series) + 1)  # a legend row, relative to a panel's height
    fig = _new_figure(11.0, 7.6 + 3.6 * legend_h)
    gs = fig.add_gridspec(4, 2, height_ratios=[1, legend_h, 1, legend_h])
    ax_a, ax_b = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    ax_c1, ax_c2 = fig.add_subplot(gs[2, 0]), fig.add_subplot(gs[2, 1])
    legend_axes = {ax: fig.add_subplot(gs[row, col]) for ax, row, col in
                   ((ax_a, 1, 0), (ax_b, 1, 1), (ax_c1, 3, 0), (ax_c2, 3, 1))}  # fmt: skip

    n_iter = table["iteration"].nunique()
    markevery = max(1, n_iter // 12)
    for (label, _, sub), st in zip(series, styles, strict=True):
        g = sub.groupby("iteration")["target_mean"]
        stats = pd.DataFrame({"mean": g.mean(), "min": g.min(), "max": g.max()})
        ax_a.fill_between(
            stats.index, stats["min"], stats["max"], color=st["color"], alpha=0.15, linewidth=0
        )
        for edge in ("min", "max"):  # the band's edges in the series' line style (greyscale)
            ax_a.plot(stats.index, stats[edge], color=st["color"], linestyle=st["linestyle"],
                      linewidth=0.7, alpha=0.7)  # fmt: skip
        n_seeds = sub["run_id"].nunique()
        ax_a.plot(
            stats.index,
            stats["mean"],
            color=st["color"],
            linestyle=st["linestyle"],
            marker=st["marker"],
            markevery=markevery,
            markersize=5,
            markerfacecolor=st["color"] if st["filled"] else "white",
            label=f"{label} ({n_seeds} seed{'s' if n_seeds != 1 else ''})",
        )
    ax_a.set_title("(a) target mean per iteration", fontsize=10)
    ax_a.set_xlabel("iteration i")
    ax_a.set_ylabel("target mean, mean of y_i (return)")
    ax_a.xaxis.set_major_locator(MaxNLocator(integer=True))

    panels = (
        (ax_b, "fit_val_mse", f"(b) {y_label} vs validation fit error",
         "validation MSE of the fit of Q_i (return²)"),
        (ax_c1, "target_mean", f"(c) {y_label} vs target mean", "target mean (return)"),
        (ax_c2, "policy_value", f"(c) {y_label} vs policy value",
         "policy value of π_i (rollout return)"),
    )  # fmt: skip
    for ax, x_name, title, xlabel in panels:
        for (label, combo, sub), st in zip(series, styles, strict=True):
            pts = sub[[x_name, y_name]].dropna()
            ax.scatter(
                pts[x_name],
                pts[y_name],
                s=22,
                marker=st["marker"],
                facecolors=st["color"] if st["filled"] else "none",
                edgecolors=st["color"],
                alpha=0.75,
                linewidths=1.0,
                label=label + _corr_text(corr, combo, x_name),
            )
        xs = table[x_name].dropna()
        if x_name == "fit_val_mse" and len(xs) and xs.min() > 0 and xs.max() / xs.min() > 100:
            ax.set_xscale("log")
            xlabel += ", log scale"
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(y_axis)
        ax.set_ylim(-0.05, 1.05)
    for ax, leg_ax in legend_axes.items():
        ax.grid(True, alpha=0.3)
        leg_ax.axis("off")
        handles, labels = ax.get_legend_handles_labels()
        title = (
            "line: mean over seeds, band: min-max"
            if ax is ax_a
            else "r: Pearson, ρ: Spearman, n: points"
        )
        leg_ax.legend(handles, labels, loc="upper center", fontsize=8, title=title,
                      title_fontsize=8, frameon=False)  # fmt: skip
    fig.suptitle(
        "Figure 2: targets, fit error and policy performance (one point per iteration and run)",
        fontsize=11,
    )
    return fig


def save_figure(fig, out_dir: Path, stem: str) -> list[Path]:
    """``stem.png`` (DPI) and ``stem.pdf`` in ``out_dir``."""
    paths = [out_dir / f"{stem}.png", out_dir / f"{stem}.pdf"]
    # The constrained layout of a first draw can predate the final tick labels (a y label then
    # sticks out of the figure); one draw beforehand settles it.
    fig.draw_without_rendering()
    for p in paths:
        fig.savefig(p, dpi=DPI)
    return paths
