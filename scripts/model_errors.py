"""A learned model's errors against its cost: one-step and open-loop k-step errors on the model's
held-out states, and the compiled cost per state-step, for each of several model settings on
the same data.

    python scripts/model_errors.py env=acrobot --variant raw: \
        --variant sincos:dynamics.angles=sincos
    python scripts/model_errors.py env=acrobot --variant 'big:dynamics.hidden=[200,200];dynamics.members=7'
    python scripts/model_errors.py env=acrobot dataset=acrobot_expert --variant ...

Every error is a wrapped difference on the env's periodic variables (an angle off by 2 pi is
right), whatever the model's own setting, so that the settings compare on one scale; the raw
(unwrapped) k-step error of the first angle is printed beside it. The k-step errors follow
``qmax.models.learned.quality.open_loop_errors``: random actions chosen on the true states, the
model never corrected, over the rows whose true trajectory has not terminated. The cost is the
compiled episodes' (the ensemble mean, a random one-hidden-layer Q-network's greedy actions):
seconds per state-step on one thread, the fit's wall time beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from benchmarks.common import compose_typed  # noqa: E402
from qmax.data import sources  # noqa: E402
from qmax.method import backends  # noqa: E402
from qmax.method.networks import QNetwork  # noqa: E402
from qmax.models import builders  # noqa: E402
from qmax.models.learned import angles  # noqa: E402
from qmax.models.learned.quality import open_loop_errors  # noqa: E402


def measure(c, k_steps: tuple[int, ...], cost_rows: int, cost_steps: int) -> dict:
    prep = sources.prepare(sources.Request.of(c))
    data = prep.load()
    env = prep.env
    t0 = time.perf_counter()
    model = builders.build(c.dynamics, env, data, c.dataset.cache_dir, c.seed)
    build_s = time.perf_counter() - t0
    held = data.subset(model.val_idx)
    p = env.periodic
    out = {"fit_s": model.report.seconds, "from_cache": model.from_cache, "build_s": build_s}
    tr = model.mean(held.s_t, held.a_t)
    err = angles.difference(tr.s_tp1, held.s_tp1, p)
    var = angles.wrapped_change(held.s_t, held.s_tp1, p).var(0)
    for j, name in enumerate(env.state_names):
        out[f"nmse1_{name}"] = float(err[:, j].square().mean() / var[j])

    def random_actions():
        """Random actions from a fresh seeded stream: every k-step error sees the same ones."""
        g = torch.Generator().manual_seed(0)
        return lambda s: torch.randint(env.n_actions, (s.shape[0],), generator=g)

    for k in k_steps:
        rmse, counted = open_loop_errors(model.mean, env, held.s_t, k, random_actions(), p)
        for j, name in enumerate(env.state_names):
            out[f"rmse{k}_{name}"] = float(rmse[j])
        out[f"counted{k}"] = counted
        raw, _ = open_loop_errors(model.mean, env, held.s_t, k, random_actions())
        out[f"rmse{k}_{env.state_names[0]}_unwrapped"] = float(raw[0])
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(0), state_dim=env.state_dim,
                   n_actions=env.n_actions)  # fmt: skip
    starts = held.s_t[:cost_rows]
    backends.episodes(model, net, starts[:8], 2, c.backend)  # the kernel's compile or load
    t0 = time.process_time()
    lengths, _ = backends.episodes(model, net, starts, cost_steps, c.backend)
    cpu = time.process_time() - t0
    out["us_per_state_step"] = 1e6 * cpu / float(lengths.sum())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", action="append", required=True,
                    help="NAME:override;override (dynamics settings of one model)")  # fmt: skip
    ap.add_argument("--k", type=int, action="append", default=None, help="k-step horizons")
    ap.add_argument("--cost-rows", type=int, default=2000)
    ap.add_argument("--cost-steps", type=int, default=500)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("overrides", nargs="*")
    args = ap.parse_args()
    torch.set_num_threads(1)
    ks = tuple(args.k or (20,))
    rows = {}
    for spec in args.variant:
        name, _, extra = spec.partition(":")
        c = compose_typed(["dynamics=learned", *args.overrides, *filter(None, extra.split(";"))])
        rows[name] = measure(c, ks, args.cost_rows, args.cost_steps)
        print(name, json.dumps({k: round(v, 5) for k, v in rows[name].items()}), flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"overrides": args.overrides, "variants": rows}, indent=1))


if __name__ == "__main__":
    main()
