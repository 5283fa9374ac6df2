"""d3rlpy's scored runs in a study's experiment (``src/peers.py score``: each checkpoint played
by qmax's evaluator): per algorithm and seed, the data, the checkpoints scored, the final
checkpoint's success and the best in hindsight (with its step).

    python docs/results/continuous/peer_runs.py --tracking-uri sqlite:///STORE/mlflow.db \\
        --experiment qmax-continuous-screen
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mlflow.tracking import MlflowClient


def regime(tags: dict, params: dict) -> str:
    """The data regime of a scored peer run: its export folder's (``peers.sh``:
    ``data/peers/<env>-<regime>/policies/<algorithm>_seed<seed>``), else the dataset's source."""
    folder = Path(tags.get("peer_folder", ""))
    env = params.get("env.name", "")
    if folder.parent.name == "policies" and folder.parent.parent.name.startswith(f"{env}-"):
        return folder.parent.parent.name[len(env) + 1 :]
    return tags.get("dataset", params.get("dataset.name", "?"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tracking-uri", required=True)
    ap.add_argument("--experiment", required=True)
    args = ap.parse_args()
    client = MlflowClient(args.tracking_uri)
    exp = client.get_experiment_by_name(args.experiment)
    if exp is None:
        raise SystemExit(f"no experiment {args.experiment!r} in {args.tracking_uri}")
    runs = client.search_runs(
        [exp.experiment_id], filter_string="tags.mode LIKE 'd3rlpy%'", max_results=5000
    )
    print(
        "algorithm            env                      data              seed  checkpoints  final   best (step)"
    )
    for r in sorted(runs, key=lambda r: (r.data.params.get("env.name", ""), r.data.tags.get("dataset", ""),
                                         r.data.tags["mode"], int(r.data.params.get("seed", 0)))):  # fmt: skip
        h = sorted(client.get_metric_history(r.info.run_id, "success_rate"), key=lambda m: m.step)
        if not h:
            continue
        best = max(m.value for m in h)
        at = next(m.step for m in h if m.value == best)
        data = regime(r.data.tags, r.data.params)
        print(f"{r.data.tags['mode']:20s} {r.data.params.get('env.name', '?'):24s} {data:17s} "
              f"{r.data.params.get('seed', '?'):>4s}  {len(h):11d}  {h[-1].value:.3f}   {best:.3f} ({at})")  # fmt: skip


if __name__ == "__main__":
    main()
