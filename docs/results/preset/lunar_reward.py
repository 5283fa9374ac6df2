"""Where the lunar lander's learned reward fails: its one-step reward error on the model's
held-out transitions, split into the terminal steps (Gymnasium's -100 crash / +100 at rest) and
the others (the shaping difference minus fuel), beside the formula of that difference applied to
the model's predicted next state, and the exact formula on the logged one.

    python docs/results/preset/lunar_reward.py dataset=expert dataset.cache_dir=STORE/data/cache

The model is the preset's (``experiment=offline``), fitted or read from the cache as a run would.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "src"))

from benchmarks.common import compose_typed  # noqa: E402
from qmax.data import sources  # noqa: E402
from qmax.models import builders  # noqa: E402

FUEL = {1: 0.03, 2: 0.3, 3: 0.03}  # a side engine's frame, the main engine's (discrete lander)


def shaping(s: torch.Tensor) -> torch.Tensor:
    """Gymnasium's ``-100 |(x, y)| - 100 |(vx, vy)| - 100 |angle| + 10 (left + right)``."""
    return (
        -100 * torch.hypot(s[:, 0], s[:, 1]) - 100 * torch.hypot(s[:, 2], s[:, 3])
        - 100 * s[:, 4].abs() + 10 * s[:, 6] + 10 * s[:, 7]
    )  # fmt: skip


def formula(s_t: torch.Tensor, a_t: torch.Tensor, s_tp1: torch.Tensor) -> torch.Tensor:
    """The reward of a non-terminal step: ``shaping(s_tp1) - shaping(s_t) - fuel(a_t)``."""
    fuel = torch.zeros(len(a_t), dtype=torch.float64)
    for a, f in FUEL.items():
        fuel[a_t == a] = f
    return shaping(s_tp1) - shaping(s_t) - fuel


def main(overrides: list[str]) -> None:
    c = compose_typed(["experiment=offline", "env=lunarlander", *overrides])
    prep = sources.prepare(sources.Request.of(c))
    data = prep.load()
    model = builders.build(c.dynamics, prep.env, data, c.dataset.cache_dir, c.seed)
    held = data.subset(model.val_idx)
    pred = model.mean(held.s_t, held.a_t)
    term, other = held.terminal_t, ~held.terminal_t
    r = held.r_t

    def nmse(err: torch.Tensor, rows: torch.Tensor) -> float:
        return float(err[rows].square().mean() / r[rows].var())

    err = pred.r_t - r
    exact = formula(held.s_t, held.a_t, held.s_tp1) - r
    on_pred = formula(held.s_t, held.a_t, pred.s_tp1) - r
    print(f"held-out transitions {len(held)}, terminal {int(term.sum())}")
    print(f"learned reward: NMSE {nmse(err, torch.ones_like(term)):.3f} on all, "
          f"{nmse(err, other):.3f} on the non-terminal steps (RMSE {err[other].square().mean().sqrt():.2f})")
    print(f"formula on the logged s_tp1, non-terminal: max |error| {exact[other].abs().max():.1e}")
    print(f"formula on the predicted s_tp1, non-terminal: NMSE {nmse(on_pred, other):.3f}")
    print("terminal steps, logged reward:   ", [round(float(x)) for x in r[term]])
    print("terminal steps, learned reward:  ", [round(float(x), 1) for x in pred.r_t[term]])
    p = torch.sigmoid(model.classifier.logits(held.s_tp1))
    print("terminal steps, p(terminal):     ", [round(float(x), 2) for x in p[term]])
    print(f"non-terminal steps called terminal: {int((p[other] > 0.5).sum())} of {int(other.sum())}")


if __name__ == "__main__":
    main(sys.argv[1:])
