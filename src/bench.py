"""Benchmark: qmax's hot paths against a straightforward PyTorch implementation, in one process.

    python src/bench.py            # the paper's settings (about 3-5 minutes on 2 cores)
    python src/bench.py --quick    # smaller workloads, for a first look (about 1 minute)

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
import copy
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from qmax import cartpole, targets  # noqa: E402
from qmax.data import collect  # noqa: E402
from qmax.experiment import (  # noqa: E402
    EvalSettings,
    FitSettings,
    NetworkSettings,
    ProbeSettings,
    RolloutSettings,
    evaluate_greedy,
    greedy_rollout_values,
    probe_states,
    run_loop,
)
from qmax.fit import fit, split_indices  # noqa: E402
from qmax.networks import QNetwork, inputs  # noqa: E402

PAPER = {
    "size": 20000,
    "horizon": 500,
    "gamma": 0.99,
    "episodes": 1000,
    "steps": 5000,
    "probe": 10000,
    "patience": 50,
    "max_epochs": 1000,
}
QUICK = {**PAPER, "size": 5000, "horizon": 200, "episodes": 200, "steps": 2000, "probe": 2000}
ADAM = {"lr": 0.01, "betas": (0.9, 0.999), "eps": 1e-8}
BATCH = 100


# -- the reference: plain PyTorch, as a user would first write it -------------------------------
class RefQ(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(
            torch.nn.Linear(5, 64), torch.nn.ReLU(), torch.nn.Linear(64, 1)
        )

    def forward(self, x):
        return self.net(x).squeeze(-1)

    def greedy(self, s):
        with torch.no_grad():
            s32 = s.float()
            q0 = self(torch.cat([s32, torch.zeros(len(s), 1)], 1))
            q1 = self(torch.cat([s32, torch.ones(len(s), 1)], 1))
            return (q1 > q0).long()


def ref_from(ours: QNetwork) -> RefQ:
    ref = RefQ()
    ref.net.load_state_dict(ours.state_dict())
    return ref


def ref_fit(model, x_tr, y_tr, x_va, y_va, patience, max_epochs, seed):
    loader = torch.utils.data.DataLoader(
        torch.utils.data.TensorDataset(x_tr, y_tr),
        batch_size=BATCH,
        shuffle=True,
        generator=torch.Generator().manual_seed(seed),
    )
    opt = torch.optim.Adam(model.parameters(), **ADAM)
    loss_fn = torch.nn.MSELoss()

    def val_loss():
        with torch.no_grad():
            return loss_fn(model(x_va), y_va).item()

    best, best_epoch, best_state, steps, epoch = (
        val_loss(),
        0,
        copy.deepcopy(model.state_dict()),
        0,
        0,
    )
    while epoch < max_epochs:
        epoch += 1
        for xb, yb in loader:
            opt.zero_grad()
            loss_fn(model(xb), yb).backward()
            opt.step()
            steps += 1
        v = val_loss()
        if v < best:
            best, best_epoch, best_state = v, epoch, copy.deepcopy(model.state_dict())
        elif epoch - best_epoch >= patience:
            break
    model.load_state_dict(best_state)
    return {"val_mse": best, "epochs": epoch, "steps": steps}


def ref_rollout(policy, s, horizon, gamma, counter=None):
    value = torch.zeros(len(s), dtype=torch.float64)
    alive = torch.ones(len(s), dtype=torch.bool)
    for k in range(horizon):
        if counter is not None:
            counter[0] += int(alive.sum())
        s_next = cartpole.step(s, policy(s))
        value += torch.where(alive, gamma**k * cartpole.reward(s_next), 0.0)
        alive &= ~cartpole.terminal(s_next)
        s = s_next
        if not alive.any():
            break
    return value


def ref_evaluate(policy, start, steps, counter=None):
    s = start
    alive = torch.ones(len(s), dtype=torch.bool)
    lengths = torch.full((len(s),), steps)
    for t in range(1, steps + 1):
        if counter is not None:
            counter[0] += int(alive.sum())
        s = cartpole.step(s, policy(s))
        ended = alive & cartpole.terminal(s)
        lengths[ended] = t
        alive &= ~ended
        if not alive.any():
            break
    return float(alive.double().mean()), float(lengths.double().mean())


# -- timing -------------------------------------------------------------------------------------
def timed(fn):
    """``fn()`` and the CPU seconds this process spent in it (robust to a busy machine)."""
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def setup(w):
    """The dataset and a policy that balances: the most successful of our first 6 iterations.

    A policy that balances is the expensive case: its rollouts and episodes run to the end.
    """
    data = collect(w["size"], 0)
    results = run_loop(
        data,
        mode="max",
        model=cartpole.TrueModel(),
        network=NetworkSettings((64,), "relu"),
        fit_settings=FitSettings(
            **ADAM,
            batch_size=BATCH,
            patience=w["patience"],
            max_epochs=w["max_epochs"],
            val_fraction=0.3,
            warm_start=True,
        ),
        rollout=RolloutSettings(w["horizon"], w["gamma"]),
        evaluation=EvalSettings(w["episodes"], w["steps"], 0),
        probe=ProbeSettings(w["probe"], 0.2095),
        iterations=6,
        seed=0,
        backend="numba",
    )
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(0))
    net.load_state_dict(max(results, key=lambda r: r.metrics["success_rate"]).q_state)
    return data, net


def one_iteration_ours(data, net, w, backend, start, probe_s):
    """Rollouts (data + probe), max targets, evaluation and the next fit: one iteration."""
    t = {}
    live = ~data.terminal_t
    settings = RolloutSettings(w["horizon"], w["gamma"])
    v = torch.zeros(len(data), dtype=torch.float64)
    (v_live, t["rollout"]) = timed(
        lambda: greedy_rollout_values(
            cartpole.TrueModel(), net, data.s_tp1[live], settings, backend
        )
    )
    v[live] = v_live
    probe_tr = [cartpole.step(probe_s, torch.full((len(probe_s),), a)) for a in (0, 1)]
    probe_next = torch.cat(probe_tr)
    _, t["probe"] = timed(
        lambda: greedy_rollout_values(
            cartpole.TrueModel(), net, probe_next[~cartpole.terminal(probe_next)], settings, backend
        )
    )
    y, _ = targets.max_target(data.r_t, v, None, data.terminal_t, w["gamma"])
    ev, t["eval"] = timed(lambda: evaluate_greedy(net, start, w["steps"], backend))
    g = torch.Generator().manual_seed(0)
    tr, va = split_indices(len(data), 0.3, g)
    x = inputs(data.s_t, data.a_t)
    y32 = y.float()
    net2 = QNetwork((64,), "relu", g)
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


def one_iteration_ref(data, net, w, start, probe_s):
    t = {}
    counts = ([0], [0])  # state-steps simulated by the data rollouts and by the evaluation
    ref = ref_from(net)
    live = ~data.terminal_t
    v = torch.zeros(len(data), dtype=torch.float64)
    v_live, t["rollout"] = timed(
        lambda: ref_rollout(ref.greedy, data.s_tp1[live], w["horizon"], w["gamma"], counts[0])
    )
    v[live] = v_live
    probe_next = torch.cat([cartpole.step(probe_s, torch.full((len(probe_s),), a)) for a in (0, 1)])
    _, t["probe"] = timed(
        lambda: ref_rollout(
            ref.greedy, probe_next[~cartpole.terminal(probe_next)], w["horizon"], w["gamma"]
        )
    )
    y = torch.where(data.terminal_t, data.r_t, data.r_t + w["gamma"] * v)
    (success, _), t["eval"] = timed(lambda: ref_evaluate(ref.greedy, start, w["steps"], counts[1]))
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


def peak_memory_mib(quick: bool) -> float:
    """Peak RSS of a fresh process running one smoke-free iteration of ours (a job's footprint)."""
    code = (
        "import sys, resource; sys.argv=['bench']; sys.path.insert(0, 'src');"
        "import bench, torch; torch.set_num_threads(1);"
        f"w = bench.QUICK if {quick} else bench.PAPER;"
        "data, net = bench.setup(w);"
        "start = bench.cartpole.reset_states(w['episodes'], torch.Generator().manual_seed(0));"
        "bench.one_iteration_ours(data, net, w, 'numba', start, bench.probe_states(w['probe'], 0.2095));"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).parent.parent,
    )
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="smaller workloads")
    parser.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    w = QUICK if args.quick else PAPER
    print(f"workload: {json.dumps(w)}")
    data, net = setup(w)
    start = cartpole.reset_states(w["episodes"], torch.Generator().manual_seed(0))
    probe_s = probe_states(w["probe"], 0.2095)

    one_iteration_ours(
        data, net, {**w, "horizon": 2, "steps": 2, "max_epochs": 1}, "numba", start[:2], probe_s[:2]
    )  # compile
    ours, t_ours = one_iteration_ours(data, net, w, "numba", start, probe_s)
    ours_t, t_ours_t = one_iteration_ours(data, net, w, "torch", start, probe_s)
    ref, t_ref = one_iteration_ref(data, net, w, start, probe_s)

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
        f"\n{'figure':44s} {'reference':>12s} {'ours(torch)':>12s} {'ours(numba)':>12s} {'ratio numba/ref':>16s}"
    )
    for name, r, ot, on in rows:
        ratio = r / on if "seconds" in name else on / r
        print(f"{name:44s} {r:12.4g} {ot:12.4g} {on:12.4g} {ratio:15.1f}x")
    print("\nphase seconds (reference | ours torch | ours numba):")
    for k in t_ref:
        print(f"  {k:8s} {t_ref[k]:8.2f} | {t_ours_t[k]:8.2f} | {t_ours[k]:8.2f}")
    print("\nsame computation? (reference | ours torch | ours numba)")
    print(f"  simulated: {n_roll} data-rollout state-steps, {n_eval} evaluation episode-steps")
    for k in ("target_mean", "success_rate", "val_mse", "epochs", "steps"):
        print(f"  {k:12s} {ref[k]:12.5g} | {ours_t[k]:12.5g} | {ours[k]:12.5g}")
    mem = peak_memory_mib(args.quick)
    print(f"\npeak memory of one job (RSS, one iteration, numba backend): {mem:.0f} MiB")
    print(
        f"this process's peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB"
    )
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "rows": rows,
                    "t_ref": t_ref,
                    "t_ours_torch": t_ours_t,
                    "t_ours_numba": t_ours,
                    "ref": ref,
                    "ours_torch": ours_t,
                    "ours_numba": ours,
                    "peak_mib": mem,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
