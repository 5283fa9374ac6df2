"""Compare two sweeps' metric histories run by run (mode, seed): every metric both logged, at
every step, except the wall times. Prints one line per metric family and the verdict.

    python docs/results/paper-exact/compare.py qmax-speed17 qmax-speed19 [--uri sqlite:///mlflow.db]
"""

import argparse
import math
from collections import defaultdict

from mlflow.tracking import MlflowClient


def histories(client: MlflowClient, experiment: str) -> dict:
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'", max_results=1000)
    out = {}
    for r in runs:
        if r.data.tags.get("qmax.analysis") == "true":
            continue
        key = (r.data.params["mode"], int(r.data.params["seed"]))
        out[key] = {
            m: {h.step: h.value for h in client.get_metric_history(r.info.run_id, m)}
            for m in r.data.metrics
            if not m.startswith("time_")
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--uri", default="sqlite:///mlflow.db")
    args = ap.parse_args()
    client = MlflowClient(args.uri)
    old, new = histories(client, args.old), histories(client, args.new)
    print(f"runs: {args.old} {len(old)}, {args.new} {len(new)}, common {len(old.keys() & new.keys())}")
    only = defaultdict(set)
    equal, values, worst = 0, 0, defaultdict(float)
    for key in sorted(old.keys() & new.keys()):
        for m in sorted(old[key].keys() | new[key].keys()):
            if m not in new[key] or m not in old[key]:
                only[args.old if m in old[key] else args.new].add(m)
                continue
            a, b = old[key][m], new[key][m]
            for step in sorted(a.keys() | b.keys()):
                values += 1
                x, y = a.get(step), b.get(step)
                if x == y or (x is not None and y is not None and math.isnan(x) and math.isnan(y)):
                    equal += 1
                else:
                    worst[m] = max(worst[m], abs((x or 0.0) - (y or 0.0)))
    for name, metrics in only.items():
        print(f"logged only in {name}: {', '.join(sorted(metrics))}")
    print(f"values compared (run x metric x step): {values}; bit-identical: {equal}")
    for m, d in sorted(worst.items()):
        print(f"  {m}: largest difference {d:.3e}")
    print("IDENTICAL" if equal == values else "DIFFERENT")


if __name__ == "__main__":
    main()
