"""Would a rest rule let the lunar lander's learned model see a landing? In the data, and on the
model's own rollouts: Gymnasium ends a landing when Box2D puts the resting lander to sleep (its
velocities are then exactly 0); a rest rule would end a model rollout where both legs are down and
the speeds (|vx|, |vy|, |angular velocity|) are below a threshold. This prints

* the data's landings and their resting frames (both legs down, slow) at a few thresholds;
* rollouts of the data's own heuristic (``builtin:heuristic``, the expert's policy) on the model's
  mean from the data's episode starts, 600 steps: how many reach such a rest;
* the open-loop error of the model: each logged episode's actions replayed on the model from its
  first state, the median |error| per state variable after k steps, beside the data's std.

    python docs/results/preset/lunar_rest.py dataset=expert dataset.cache_dir=STORE/data/cache

The model is the preset's (``experiment=offline``), fitted or read from the cache as a run would.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "src"))

from benchmarks.common import compose_typed  # noqa: E402
from qmax.data import episode_starts, sources  # noqa: E402
from qmax.data.behaviour import _heuristic  # noqa: E402
from qmax.models import builders  # noqa: E402


def main(overrides: list[str]) -> None:
    c = compose_typed(["experiment=offline", "env=lunarlander", *sys.argv[1:]])
    prep = sources.prepare(sources.Request.of(c))
    data = prep.load()
    model = builders.build(c.dynamics, prep.env, data, c.dataset.cache_dir, c.seed)
    s1, r = data.s_tp1, data.r_t
    land = data.terminal_t & (r > 50)
    crash = data.terminal_t & (r < -50)
    print(
        "terminals:",
        int(data.terminal_t.sum()),
        "landings",
        int(land.sum()),
        "crashes",
        int(crash.sum()),
    )
    legs = (s1[:, 6] > 0.5) & (s1[:, 7] > 0.5)
    sp = torch.stack([s1[:, 2].abs(), s1[:, 3].abs(), s1[:, 5].abs()], 1)
    print(
        "landing s_tp1 |vx| |vy| |w| max:",
        sp[land].max(0).values.tolist(),
        "legs",
        legs[land].float().mean().item(),
    )
    for thr in (0.002, 0.005, 0.01, 0.02, 0.05):
        rest = legs & (sp < thr).all(1)
        print(
            f"thr {thr}: rest frames {int(rest.sum())}, of which terminal landings {int((rest & land).sum())}, rest & non-terminal {int((rest & ~data.terminal_t).sum())}"
        )
    # rollouts of the heuristic on the model's mean from the data's episode starts
    starts = data.s_t[episode_starts(data)]
    s = starts.clone()
    n = len(s)
    first = {thr: torch.full((n,), -1) for thr in (0.005, 0.01, 0.02, 0.05)}
    dead = torch.zeros(n, dtype=torch.bool)
    minsp = torch.full((n,), 9.0)
    legs_any = torch.zeros(n, dtype=torch.bool)
    for k in range(600):
        a = torch.from_numpy(_heuristic(s.numpy().astype(np.float32))).long()
        tr = model.mean(s, a)
        s = tr.s_tp1
        dead |= tr.terminal_t
        lg = (s[:, 6] > 0.5) & (s[:, 7] > 0.5)
        legs_any |= lg & ~dead
        spd = torch.stack([s[:, 2].abs(), s[:, 3].abs(), s[:, 5].abs()], 1).max(1).values
        minsp = torch.where(lg & ~dead, torch.minimum(minsp, spd), minsp)
        for thr, f in first.items():
            hit = lg & (spd < thr) & (f < 0) & ~dead
            f[hit] = k
    print(f"model rollouts of the heuristic from {n} data starts, 600 steps:")
    print(
        "  ended by the classifier:",
        int(dead.sum()),
        " both legs down at some step:",
        int(legs_any.sum()),
    )
    for thr, f in first.items():
        ok = f >= 0
        print(
            f"  rest rule thr {thr}: reached by {int(ok.sum())}/{n}, at step {f[ok].float().mean().item() if ok.any() else float('nan'):.0f} on average"
        )
    print(
        "  min speed with legs down (quantiles):",
        torch.quantile(minsp[legs_any], torch.tensor([0.1, 0.5, 0.9], dtype=minsp.dtype)).tolist()
        if legs_any.any()
        else None,
    )
    # open-loop: the logged actions replayed on the model from each episode's start; error vs logged states
    st = episode_starts(data).nonzero().flatten().tolist() + [len(data)]
    names = ["x", "y", "vx", "vy", "angle", "w", "legL", "legR"]
    errs = {k: [] for k in (1, 5, 10, 20, 50, 100)}
    for i, j in zip(st[:-1], st[1:], strict=True):
        s = data.s_t[i : i + 1].clone()
        for k in range(1, min(j - i, 101) + 1):
            s = model.mean(s, data.a_t[i + k - 1 : i + k]).s_tp1
            if k in errs:
                errs[k].append((s[0] - data.s_tp1[i + k - 1]).abs())
    print("open-loop |error| (median over episodes) of the logged actions replayed on the model:")
    for k, e in errs.items():
        if e:
            m = torch.stack(e).median(0).values
            print(
                f"  k={k:3d} ({len(e)} episodes): "
                + "  ".join(f"{n} {v:.3f}" for n, v in zip(names, m.tolist(), strict=True))
            )
    sd = data.s_t.std(0)
    print("  the data's std:   " + "  ".join(f"{n} {v:.3f}" for n, v in zip(names, sd.tolist(), strict=True)))


if __name__ == "__main__":
    main(sys.argv[1:])
