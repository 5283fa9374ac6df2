"""Seconds per iteration and peak memory against the data's size and the horizon
(``python src/bench.py --scaling``)."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
from pathlib import Path

import torch

from benchmarks.common import ADAM, BATCH, ROOT, compose_typed, setup, timed, workload
from qmax import envs
from qmax.data import episode_starts, load_or_collect
from qmax.loop.rows import probe_transitions
from qmax.method import targets
from qmax.method.backends import evaluate, next_state_values, rollout_values
from qmax.method.fit import fit, split_indices
from qmax.method.networks import QNetwork, inputs
from qmax.models import EquationsModel

# -- scaling: seconds per iteration and peak memory against data size and horizon ----------------
SIZES = (20_000, 100_000, 500_000)
HORIZONS = (100, 500, 2_000)
SCALING_EPOCHS = 20  # fit epochs timed per configuration (the per-epoch cost scales the rest)


def scaling_child(size: int, horizon: int, net_file: str, with_learned: bool = False) -> dict:
    """One (size, K) configuration in this (fresh) process: the phases of one paper iteration
    with a balancing policy (rollouts of the data and the probe, evaluation, model survival, fit
    epochs), and the process's peak RSS. ``with_learned``: the rollouts and model survival on
    the learned ensemble (``dynamics=learned``'s defaults, fitted once and cached beside the
    data), the evaluation on the equations."""
    env = envs.get("cartpole")
    data = load_or_collect(env, ROOT / "data" / "cache", size, 0)
    net = QNetwork((64,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    net.flat.copy_(torch.load(net_file)["flat"])
    dyn = ["dynamics=learned"] if with_learned else []
    c = compose_typed([f"dataset.size={size}", f"rollout.horizon={horizon}", *dyn])
    model = EquationsModel(env)
    if with_learned:
        from qmax.models import learned

        model = learned.build(data, c.dynamics, ROOT / "data" / "cache", torch.Generator(), env)
    probe = probe_transitions(model, env.probe.states(c.eval.probe_points), env.n_actions)
    start = env.reset_states(c.eval.episodes, torch.Generator().manual_seed(0))
    starts = data.s_t[episode_starts(data)]
    k, gamma = c.rollout.horizon, c.rollout.gamma
    rollout_values(model, net, data.s_tp1[:2], k, gamma, "numba")  # compile
    evaluate(env, net, start[:2], 2, "numba")
    t = {}
    v, t["rollout"] = timed(lambda: next_state_values(model, net, data, k, gamma, "numba"))
    _, t["probe"] = timed(lambda: next_state_values(model, net, probe, k, gamma, "numba"))
    _, t["eval"] = timed(lambda: evaluate(env, net, start, c.eval.steps, "numba"))
    if with_learned:
        from qmax.method.backends import survival

        survival(env, model, net, starts[:2], 2, "numba")  # compile
        _, t["survival"] = timed(lambda: survival(env, model, net, starts, c.eval.steps, "numba"))
    else:
        _, t["survival"] = timed(lambda: evaluate(env, net, starts, c.eval.steps, "numba"))
    y = targets.baseline_target(data.r_t, v, data.terminal_t, c.rollout.gamma).float()
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(data), 0.3, g)
    x = inputs(data.s_t, data.a_t)
    _, t_fit = timed(
        lambda: fit(
            net,
            x[tr],
            y[tr],
            x[va],
            y[va],
            **ADAM,
            batch_size=BATCH,
            patience=10**6,
            max_epochs=SCALING_EPOCHS,
            generator=g,
            backend="numba",
        )  # fmt: skip
    )
    t["fit_epoch"] = t_fit / SCALING_EPOCHS
    return {"size": size, "horizon": horizon, **t, "learned": with_learned,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip


def bench_scaling(fit_epochs: int = 100) -> list[dict]:
    """Every (size, K) in a fresh process; the table and the fitted growth exponents."""
    import math
    import tempfile

    w = workload("cartpole", False)
    env, data, net = setup(w)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        net_file = str(Path(tmp) / "net.pt")
        torch.save({"flat": net.flat.clone()}, net_file)
        configs = [(size, horizon, False) for size in SIZES for horizon in HORIZONS]
        for size, horizon, with_learned in [*configs, (SIZES[0], HORIZONS[1], True)]:
            code = (f"import sys, json; sys.path.insert(0, 'src'); import torch; from benchmarks "
                        f"import scaling; torch.set_num_threads(1); print(json.dumps(scaling.scaling_child("
                        f"{size}, {horizon}, {net_file!r}, {with_learned})))")  # fmt: skip
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True, cwd=ROOT)  # fmt: skip
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print(f"\n===== scaling (cart-pole, a balancing policy, one job, numba) =====\n"
          f"iteration = rollouts of the data's next states and the probe (2 x 10,000) + evaluation "
          f"(1,000 x 5,000) + {fit_epochs} fit epochs; surv. s: model survival (the data's episode "
          f"starts x 5,000), not in the iteration: under the true equations it is logged only with "
          f"eval.survival=true")  # fmt: skip
    print(f"{'rows':>8s} {'K':>6s} {'rollout s':>10s} {'probe s':>8s} {'eval s':>7s} "
          f"{'surv. s':>8s} {'epoch s':>8s} {'iteration s':>12s} {'peak MiB':>9s}")  # fmt: skip
    for r in rows:
        r["iteration"] = r["rollout"] + r["probe"] + r["eval"] + fit_epochs * r["fit_epoch"]
        if r["learned"]:  # model_survival is logged at every learned iteration
            r["iteration"] += r["survival"]
            print("learned model (5 members, the defaults): rollouts and model survival on it, "
                  "evaluation on the equations; survival in the iteration")  # fmt: skip
        print(f"{r['size']:8d} {r['horizon']:6d} {r['rollout']:10.2f} {r['probe']:8.2f} "
              f"{r['eval']:7.2f} {r['survival']:8.2f} {r['fit_epoch']:8.4f} {r['iteration']:12.2f} "
              f"{r['peak_mib']:9.0f}")  # fmt: skip

    def slope(xs, ys):  # least squares in log-log: the growth exponent
        lx, ly = [math.log(v) for v in xs], [math.log(v) for v in ys]
        mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
        return sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True)) / sum(
            (a - mx) ** 2 for a in lx
        )

    k_mid = HORIZONS[1]
    by_size = [r for r in rows if r["horizon"] == k_mid and not r["learned"]]
    by_k = [r for r in rows if r["size"] == SIZES[0] and not r["learned"]]
    growth = {
        "rollout_vs_rows": slope([r["size"] for r in by_size], [r["rollout"] for r in by_size]),
        "fit_epoch_vs_rows": slope([r["size"] for r in by_size], [r["fit_epoch"] for r in by_size]),
        "rollout_vs_K": slope([r["horizon"] for r in by_k], [r["rollout"] for r in by_k]),
        "probe_vs_K": slope([r["horizon"] for r in by_k], [r["probe"] for r in by_k]),
    }
    print("growth exponents (log-log least squares; 1 = linear): " +
          ", ".join(f"{k} {v:.2f}" for k, v in growth.items()))  # fmt: skip
    return [{"rows": rows, "growth": growth}]
