"""Benchmark: qmax's hot paths against a straightforward PyTorch implementation, in one process.

    python src/bench.py            # cart-pole, the paper's settings (about 3-5 minutes on 2 cores)
    python src/bench.py --quick    # smaller workloads, for a first look (about 1 minute)
    python src/bench.py --env cartpole --env acrobot --env mountaincar   # every environment
    python src/bench.py --paths        # each new path (levers, envs, fqi remedies): torch / numba
    python src/bench.py --scaling      # 20k/100k/500k rows x K = 100/500/2,000: s/iteration, memory
    python src/bench.py --against ../prev   # the same iteration on another checkout, side by side
    python src/bench.py --against ../prev --learned   # ... and a learned-model iteration

Each environment runs with its own protocol (``conf/env/<name>.yaml``: horizon, evaluation
length, probe size) on 20,000 random-policy transitions (``--quick``: smaller), and gets its own
table: compiled (numba) against our torch path and against the reference, all measured in this
run.

The reference is written the way a user would first write it: an ``nn.Module``, a shuffled
``DataLoader`` over a ``TensorDataset``, ``torch.optim.Adam`` stepped per mini-batch, early
stopping in a Python loop with ``copy.deepcopy`` of the best ``state_dict``, batched rollouts
and evaluation with masks. Both sides get the same dataset, the same starting network and the
same targets; the table prints their results next to each other (they compute the same thing:
same early-stopping rule, same targets) and the speed ratio ours / reference measured here,
now. Timings are CPU seconds of this process on one thread (``torch.set_num_threads(1)``, as a
sweep job runs): on an idle machine they equal wall time, on a shared one they are not inflated
by other processes' load.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from benchmarks.against import bench_against  # noqa: E402
from benchmarks.iteration import bench_env  # noqa: E402
from benchmarks.paths import bench_paths  # noqa: E402
from benchmarks.scaling import bench_scaling  # noqa: E402
from qmax import envs  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smaller workloads")
    parser.add_argument(
        "--env", action="append", choices=sorted(envs.ENVS), default=None,
        help="environment to benchmark (repeat for several, one table each; default: cartpole)",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    parser.add_argument(
        "--paths",
        action="store_true",
        help="only: each new path (levers, envs, fqi remedies), torch against numba",
    )
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="only: seconds per iteration and peak memory for 20k/100k/500k rows x "
        "K = 100/500/2,000",
    )
    parser.add_argument("--against", type=Path, metavar="CHECKOUT",
                        help="only: the paper iteration's phases on this checkout and on CHECKOUT "
                             "(e.g. a worktree of the previous commit), side by side")  # fmt: skip
    parser.add_argument("--learned", action="store_true",
                        help="with --against: also a learned-model max-mode iteration's phases "
                             "(its inputs from an 8-iteration run on this checkout, cached)")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.paths or args.scaling or args.against:
        results = {}
        if args.against:
            results["against"] = bench_against(args.against, with_learned=args.learned)
        if args.paths:
            results["paths"] = bench_paths()
        if args.scaling:
            results["scaling"] = bench_scaling()
    else:
        results = {name: bench_env(name, args.quick) for name in args.env or ["cartpole"]}
    print(
        f"\nthis process's peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
