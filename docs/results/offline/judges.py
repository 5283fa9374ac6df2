"""The offline judges side by side, over the peer runs of one or more reports: for each report
folder (the analysis's ``peers.csv``, one row per peer run), how many runs' reported checkpoint
works (success >= 0.99) when it is the one picked by ``policy_value`` on qmax's learned model
(``src/peers.py judge``), the one picked by d3rlpy's FQE (``src/peers.py fqe``), the final one
and the best in hindsight (an upper bound), and the mean rank correlation (Spearman, over each
run's checkpoints) of each offline score with the true success. Only the runs that both judges
scored are counted, so that the columns compare the same runs.

    python docs/results/offline/judges.py docs/results/preset/acrobot-mixed [more report folders]
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

WORKS = 0.99  # qmax.analysis.RELIABLE
PICKS = {  # column -> its peers.csv success column
    "qmax's model": "picked_success",
    "d3rlpy's FQE": "fqe_picked_success",
    "final": "final_success",
    "best in hindsight": "best_success",
}
RANKS = {"policy_value": "rank_r_policy_value", "model_survival": "rank_r_model_survival",
         "FQE": "rank_r_fqe"}  # fmt: skip


def judged_runs(peers: pd.DataFrame) -> pd.DataFrame:
    """The peer runs that both judges scored (a picked checkpoint from each)."""
    need = [PICKS["qmax's model"], PICKS["d3rlpy's FQE"]]
    if not all(c in peers for c in need):
        return peers.iloc[:0]
    return peers.dropna(subset=need)


def row(name: str, peers: pd.DataFrame) -> dict:
    runs = judged_runs(peers)
    out = {"report": name, "runs judged": f"{len(runs)} of {len(peers)}"}
    for label, col in PICKS.items():
        out[f"works: {label}"] = int((runs[col] >= WORKS).sum()) if len(runs) else "n/a"
    for label, col in RANKS.items():
        r = runs[col].dropna() if col in runs else runs.iloc[:0, 0]
        out[f"rank r: {label}"] = f"{r.mean():+.2f} (n={len(r)})" if len(r) else "n/a"
    return out


def table(folders: list[Path]) -> str:
    rows = [row(f.name, pd.read_csv(f / "peers.csv")) for f in folders]
    frame = pd.DataFrame(rows)
    head = "| " + " | ".join(frame.columns) + " |"
    rule = "|" + "---|" * len(frame.columns)
    body = ["| " + " | ".join(str(v) for v in r) + " |" for r in frame.itertuples(index=False)]
    return "\n".join([head, rule, *body])


def main(argv: list[str]) -> int:
    if not argv:
        print(__doc__)
        return 2
    folders = [Path(a) for a in argv]
    missing = [str(f) for f in folders if not (f / "peers.csv").is_file()]
    if missing:
        print(f"judges: no peers.csv in {', '.join(missing)} (run src/analyze.py --out there)")
        return 2
    print(table(folders))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
