"""Print the MLflow UI address that opens on an experiment's runs table (used by `make ui`).

MLflow 3 opens on its GenAI onboarding page; the machine-learning view of an experiment, with its
runs table and charts, is ``#/experiments/<id>?workflowType=machine_learning``. This script reads
the experiment's id straight from the SQLite store and prints that address (qmax.experiment.tracking.ui_url); without the store or the experiment it prints the experiments list in the
same view.

python scripts/ui_url.py [--db mlflow.db] [--experiment qmax-cartpole] [--port 5000]
"""

from __future__ import annotations

import argparse
import sqlite3
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def experiment_id(db: Path, name: str) -> str | None:
    """The id of the active experiment ``name`` in the SQLite store ``db`` (None if absent)."""
    if not db.is_file():
        return None
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            row = con.execute(
                "SELECT experiment_id FROM experiments WHERE name = ? AND lifecycle_stage = 'active'",
                (name,),
            ).fetchone()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    return None if row is None else str(row[0])


def ui_url(db: Path, name: str, host: str = "127.0.0.1", port: int = 5000) -> str:
    from qmax.experiment.tracking import ui_url as page  # the one definition of the address

    return page(f"http://{host}:{port}", experiment_id(db, name))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, default=ROOT / "mlflow.db", help="the SQLite store")
    parser.add_argument("--experiment", default="qmax-cartpole", help="experiment to open")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=5000)
    args = parser.parse_args()
    url = ui_url(args.db, args.experiment, args.host, args.port)
    found = experiment_id(args.db, args.experiment) is not None
    what = (
        f"the runs of {args.experiment}"
        if found
        else "the experiments (no runs of " + args.experiment + " yet)"
    )
    print(f"MLflow UI: open {url}  ({what}; Ctrl-C stops the server)", flush=True)


if __name__ == "__main__":
    main()
