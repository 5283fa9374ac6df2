"""One paper iteration per environment: the reference, our torch path and our compiled path, side
by side (``python src/bench.py``, ``--quick``, ``--env``)."""

from __future__ import annotations

import json
import subprocess
import sys

import torch

from benchmarks.common import (
    ADAM,
    BATCH,
    ROOT,
    probe_next,
    ref_evaluate,
    ref_fit,
    ref_from,
    ref_rollout,
    setup,
    timed,
    workload,
)
from qmax.method import targets
from qmax.method.backends import evaluate, rollout_values
from qmax.method.fit import fit, split_indices
from qmax.method.networks import QNetwork, inputs
from qmax.models import EquationsModel


def one_iteration_ours(env, data, net, w, backend, start, probe_s):
    """Rollouts (data + probe), max targets, evaluation and the next fit: one iteration."""
    t = {}
    live = ~data.terminal_t
    k, gamma = w["horizon"], w["gamma"]
    model = EquationsModel(env)
    v = torch.zeros(len(data), dtype=torch.float64)
    (v_live, t["rollout"]) = timed(
        lambda: rollout_values(model, net, data.s_tp1[live], k, gamma, backend)
    )
    v[live] = v_live
    nxt, term = probe_next(env, probe_s)
    _, t["probe"] = timed(lambda: rollout_values(model, net, nxt[~term], k, gamma, backend))
    y, _ = targets.max_target(data.r_t, v, None, data.terminal_t, w["gamma"])
    ev, t["eval"] = timed(lambda: evaluate(env, net, start, w["steps"], backend))
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(data), 0.3, g)
    x = inputs(data.s_t, data.a_t)
    y32 = y.float()
    net2 = QNetwork((64,), "relu", g, state_dim=env.state_dim, n_actions=env.n_actions)
    net2.flat.copy_(net.flat)
    res, t["fit"] = timed(
        lambda: fit(
            net2,
            x[tr],
            y32[tr],
            x[va],
            y32[va],
            **ADAM,
            batch_size=BATCH,
            patience=w["patience"],
            max_epochs=w["max_epochs"],
            generator=g,
            backend=backend,
        )
    )
    out = {
        "target_mean": float(y.mean()),
        "success_rate": ev.success_rate,
        "val_mse": res.val_mse,
        "epochs": res.epochs,
        "steps": res.steps,
    }
    return out, t


def cql_epoch_seconds(env, data, net, backend: str, epochs: int = 5) -> float:
    """CPU seconds per epoch of a fit with the CQL term (alpha = 1), ``epochs`` epochs."""
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(data), 0.3, g)
    x = inputs(data.s_t, data.a_t)
    y = data.r_t.float()
    net2 = QNetwork((64,), "relu", g, state_dim=env.state_dim, n_actions=env.n_actions)
    net2.flat.copy_(net.flat)
    fit(
        net2, x[tr[:200]], y[tr[:200]], x[va[:50]], y[va[:50]], **ADAM, batch_size=BATCH,
        patience=10, max_epochs=1, generator=g, backend=backend, cql_alpha=1.0,
    )  # compile  # fmt: skip
    _, seconds = timed(
        lambda: fit(
            net2,
            x[tr],
            y[tr],
            x[va],
            y[va],
            **ADAM,
            batch_size=BATCH,
            patience=10 * epochs,
            max_epochs=epochs,
            generator=g,
            backend=backend,
            cql_alpha=1.0,
        )  # fmt: skip
    )
    return seconds / epochs


def one_iteration_ref(env, data, net, w, start, probe_s):
    t = {}
    counts = ([0], [0])  # state-steps simulated by the data rollouts and by the evaluation
    ref = ref_from(net)
    live = ~data.terminal_t
    v = torch.zeros(len(data), dtype=torch.float64)
    v_live, t["rollout"] = timed(
        lambda: ref_rollout(env, ref.greedy, data.s_tp1[live], w["horizon"], w["gamma"], counts[0])
    )
    v[live] = v_live
    nxt, term = probe_next(env, probe_s)
    _, t["probe"] = timed(
        lambda: ref_rollout(env, ref.greedy, nxt[~term], w["horizon"], w["gamma"])
    )
    y = torch.where(data.terminal_t, data.r_t, data.r_t + w["gamma"] * v)
    (success, _), t["eval"] = timed(
        lambda: ref_evaluate(env, ref.greedy, start, w["steps"], counts[1])
    )
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(data), 0.3, g)
    x = inputs(data.s_t, data.a_t)
    y32 = y.float()
    res, t["fit"] = timed(
        lambda: ref_fit(ref, x[tr], y32[tr], x[va], y32[va], w["patience"], w["max_epochs"], 0)
    )
    out = {
        "target_mean": float(y.mean()),
        "success_rate": success,
        **res,
        "rollout_steps": counts[0][0],
        "eval_steps": counts[1][0],
    }
    return out, t


def peak_memory_mib(env_name: str, quick: bool) -> float:
    """Peak RSS of a fresh process running one iteration of ours (a job's footprint)."""
    code = (
        "import sys, resource; sys.argv=['bench']; sys.path.insert(0, 'src');"
        "import torch; from benchmarks import common, iteration; torch.set_num_threads(1);"
        f"w = common.workload({env_name!r}, {quick});"
        "env, data, net = common.setup(w);"
        "start = env.reset_states(w['episodes'], torch.Generator().manual_seed(0));"
        "iteration.one_iteration_ours(env, data, net, w, 'numba', start, env.probe.states(w['probe']));"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def bench_env(env_name: str, quick: bool) -> dict:
    """One environment's table: the reference, our torch path and our compiled path."""
    w = workload(env_name, quick)
    print(
        f"\n===== {env_name} =====\nworkload: {json.dumps({k: v for k, v in w.items() if k != 'overrides'})}"
    )
    env, data, net = setup(w)
    start = env.reset_states(w["episodes"], torch.Generator().manual_seed(0))
    probe_s = env.probe.states(w["probe"])

    one_iteration_ours(
        env, data, net, {**w, "horizon": 2, "steps": 2, "max_epochs": 1}, "numba", start[:2],
        probe_s[:2],
    )  # compile  # fmt: skip
    ours, t_ours = one_iteration_ours(env, data, net, w, "numba", start, probe_s)
    ours_t, t_ours_t = one_iteration_ours(env, data, net, w, "torch", start, probe_s)
    ref, t_ref = one_iteration_ref(env, data, net, w, start, probe_s)
    cql = {backend: cql_epoch_seconds(env, data, net, backend) for backend in ("torch", "numba")}

    # State-steps actually simulated, counted by the reference (the same policy from the same
    # states takes the same steps, up to rare near-tie decisions).
    n_roll, n_eval = ref["rollout_steps"], ref["eval_steps"]
    rows = [
        ("fit: Adam steps/s", ref["steps"] / t_ref["fit"], ours_t["steps"] / t_ours_t["fit"], ours["steps"] / t_ours["fit"]),
        ("rollout (data): state-steps/s", n_roll / t_ref["rollout"], n_roll / t_ours_t["rollout"], n_roll / t_ours["rollout"]),
        ("evaluation: episode-steps/s", n_eval / t_ref["eval"], n_eval / t_ours_t["eval"], n_eval / t_ours["eval"]),
        ("one iteration: seconds", sum(t_ref.values()), sum(t_ours_t.values()), sum(t_ours.values())),
    ]  # fmt: skip
    print(
        f"\nfit epoch with the CQL term (fqi.cql_alpha=1, {len(data)} x 0.7 rows): torch (autograd)"
        f" {cql['torch']:.4f} s, numba {cql['numba']:.4f} s ({cql['torch'] / cql['numba']:.1f}x);"
        f" without it: torch {t_ours_t['fit'] / ours_t['epochs']:.4f} s,"
        f" numba {t_ours['fit'] / ours['epochs']:.4f} s per epoch"
    )
    print(
        f"\n{'figure':40s} {'reference':>11s} {'ours(torch)':>11s} {'ours(numba)':>11s}"
        f" {'numba/ref':>10s} {'numba/torch':>11s}"
    )
    for name, r, ot, on in rows:
        inverse = "seconds" in name
        ratio_ref, ratio_torch = (r / on, ot / on) if inverse else (on / r, on / ot)
        print(f"{name:40s} {r:11.4g} {ot:11.4g} {on:11.4g} {ratio_ref:9.1f}x {ratio_torch:10.1f}x")
    print("\nphase seconds (reference | ours torch | ours numba):")
    for k in t_ref:
        print(f"  {k:8s} {t_ref[k]:8.2f} | {t_ours_t[k]:8.2f} | {t_ours[k]:8.2f}")
    print("\nsame computation? (reference | ours torch | ours numba)")
    print(f"  simulated: {n_roll} data-rollout state-steps, {n_eval} evaluation episode-steps")
    for k in ("target_mean", "success_rate", "val_mse", "epochs", "steps"):
        print(f"  {k:12s} {ref[k]:12.5g} | {ours_t[k]:12.5g} | {ours[k]:12.5g}")
    mem = peak_memory_mib(env_name, quick)
    print(f"\npeak memory of one job (RSS, one iteration, numba backend): {mem:.0f} MiB")
    return {
        "workload": w, "rows": rows, "t_ref": t_ref, "t_ours_torch": t_ours_t,
        "t_ours_numba": t_ours, "ref": ref, "ours_torch": ours_t, "ours_numba": ours,
        "cql_epoch_s": cql, "peak_mib": mem,
    }  # fmt: skip
