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
import copy
import dataclasses
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from hydra import compose, initialize_config_dir  # noqa: E402
from hydra.core.config_store import ConfigStore  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from qmax import envs, targets  # noqa: E402
from qmax.backends import evaluate, next_state_values, rollout_values  # noqa: E402
from qmax.config import QmaxConfig, typed  # noqa: E402
from qmax.data import collect, episode_starts, load_or_collect  # noqa: E402
from qmax.envs import EquationsModel  # noqa: E402
from qmax.fit import fit, split_indices  # noqa: E402
from qmax.loop import Settings, run_loop  # noqa: E402
from qmax.loop.rows import probe_transitions  # noqa: E402
from qmax.networks import QNetwork, inputs  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# --quick: smaller workloads (otherwise each env's own protocol from conf/, 20,000 transitions)
QUICK = ("dataset.size=5000", "rollout.horizon=200", "eval.episodes=200", "eval.steps=2000",
         "eval.probe_points=2000")  # fmt: skip


def compose_typed(overrides):
    """The typed config of ``overrides``, composed from conf/ as src/main.py does."""
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(ROOT))
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return typed(compose(config_name="config", overrides=list(overrides)))


def workload(env_name: str, quick: bool) -> dict:
    """The numbers of one env's protocol, from conf/ (composed as src/main.py does)."""
    overrides = [f"env={env_name}", *(QUICK if quick else ())]
    c = compose_typed(overrides)
    return {
        "env": env_name,
        "size": c.dataset.size,
        "horizon": c.rollout.horizon,
        "gamma": c.rollout.gamma,
        "episodes": c.eval.episodes,
        "steps": c.eval.steps,
        "probe": c.eval.probe_points,
        "patience": c.fit.patience,
        "max_epochs": c.fit.max_epochs,
        "overrides": overrides,
    }


ADAM = {"lr": 0.01, "betas": (0.9, 0.999), "eps": 1e-8}  # conf/optimizer/adam.yaml's values
BATCH = 100


# -- the reference: plain PyTorch, as a user would first write it -------------------------------
class RefQ(torch.nn.Module):
    """The reference Q-network: our network's ``to_module()``, the plain ``nn.Sequential`` of the
    same layers (sizes, activation) and parameters, evaluated the plain way (a forward per
    action)."""

    def __init__(self, net: torch.nn.Module, n_actions: int):
        super().__init__()
        self.n_actions = n_actions
        self.net = net

    def forward(self, x):
        return self.net(x).squeeze(-1)

    def greedy(self, s):
        with torch.no_grad():
            s32 = s.float()
            q = [
                self(torch.cat([s32, torch.full((len(s), 1), float(a))], 1))
                for a in range(self.n_actions)
            ]
            return torch.stack(q, 1).argmax(1)


def ref_from(ours: QNetwork) -> RefQ:
    return RefQ(ours.to_module(), ours.n_actions)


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


def ref_rollout(env, policy, s, horizon, gamma, counter=None):
    value = torch.zeros(len(s), dtype=torch.float64)
    alive = torch.ones(len(s), dtype=torch.bool)
    for k in range(horizon):
        if counter is not None:
            counter[0] += int(alive.sum())
        a = policy(s)
        s_next = env.step(s, a)
        value += torch.where(alive, gamma**k * env.reward(s, a, s_next), 0.0)
        alive &= ~env.terminal(s_next)
        s = s_next
        if not alive.any():
            break
    return value


def ref_evaluate(env, policy, start, steps, counter=None):
    s = start
    alive = torch.ones(len(s), dtype=torch.bool)
    lengths = torch.full((len(s),), steps)
    for t in range(1, steps + 1):
        if counter is not None:
            counter[0] += int(alive.sum())
        s = env.step(s, policy(s))
        ended = alive & env.terminal(s)
        lengths[ended] = t
        alive &= ~ended
        if not alive.any():
            break
    success = ~alive if env.success == "goal" else alive
    return float(success.double().mean()), float(lengths.double().mean())


# -- timing -------------------------------------------------------------------------------------
def timed(fn):
    """``fn()`` and the CPU seconds this process spent in it (robust to a busy machine)."""
    t0 = time.process_time()
    out = fn()
    return out, time.process_time() - t0


def setup(w):
    """The env, its dataset and our best policy: the most successful of our first 6 iterations.

    A policy that succeeds is the expensive case for cart-pole (its rollouts and episodes run to
    the end); for the goal tasks a failing one is (it never stops early).
    """
    env = envs.get(w["env"])
    data = collect(env, w["size"], 0)
    cfg = compose_typed([*w["overrides"], "iterations=6"])
    results = run_loop(data, Settings.of(cfg), env=env, model=EquationsModel(env))
    shape = {"state_dim": env.state_dim, "n_actions": env.n_actions}
    net = QNetwork((64,), "relu", torch.Generator().manual_seed(0), **shape)
    net.load_state_dict(max(results, key=lambda r: r.metrics["success_rate"]).q_state)
    return env, data, net


def probe_next(env, probe_s):
    """Every action from the probe states: the next states (A P, d) and their terminal flags."""
    s = probe_s.repeat(env.n_actions, 1)
    a = torch.arange(env.n_actions).repeat_interleave(len(probe_s))
    s_next = env.step(s, a)
    return s_next, env.terminal(s_next)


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
        "import bench, torch; torch.set_num_threads(1);"
        f"w = bench.workload({env_name!r}, {quick});"
        "env, data, net = bench.setup(w);"
        "start = env.reset_states(w['episodes'], torch.Generator().manual_seed(0));"
        "bench.one_iteration_ours(env, data, net, w, 'numba', start, env.probe.states(w['probe']));"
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


# -- the new paths: torch against compiled, whole iterations ---------------------------------------
LEARNED_PATH = ("dynamics=learned", "dynamics.members=5", "dynamics.max_epochs=15")
PATHS = {  # name -> overrides of a small cart-pole (or other env) experiment
    "paper settings (action-input head)": (),
    "targets.actions=all": ("targets.actions=all",),
    "network.head=per_action": ("network.head=per_action",),
    "network.normalize=true": ("network.normalize=true",),
    "network.average=3": ("network.average=3",),
    "all four levers together": ("targets.actions=all", "network.head=per_action",
                                 "network.normalize=true", "network.average=3"),
    "env=acrobot": ("env=acrobot",),
    "env=mountaincar": ("env=mountaincar",),
    "fqi double + clip + delayed": ("mode=fqi", "fqi.double=true", "fqi.clip=true",
                                    "fqi.target_every=2"),
    "fqi cql_alpha=1": ("mode=fqi", "fqi.cql_alpha=1.0"),
    # the learned ensemble (qmax.learned_kernels: rollouts and model_survival compiled); its
    # K-step error checks stay torch, policy_value_true runs on the equations' kernels
    "learned (5 members, mean)": LEARNED_PATH,
    "learned, one member per rollout": (*LEARNED_PATH, "dynamics.members_use=random_rollout"),
    "learned, pessimism=penalty": (*LEARNED_PATH, "dynamics.pessimism=penalty"),
    "learned, pessimism=min_members": (*LEARNED_PATH, "dynamics.pessimism=min_members"),
    "learned reward and termination": (*LEARNED_PATH, "dynamics.reward=learned",
                                       "dynamics.termination=learned"),
}  # fmt: skip
PATH_WORKLOAD = (  # small enough for the torch path, the same for both backends
    "dataset.size=5000", "rollout.horizon=200", "eval.episodes=200", "eval.steps=1000",
    "eval.probe_points=500", "iterations=4", "fit.max_epochs=20", "fit.patience=1000",
)  # fmt: skip


def bench_paths() -> list[dict]:
    """CPU seconds of a 4-iteration run (fixed 20 fit epochs each) per path and backend."""
    print(f"\n===== new paths: torch against compiled =====\nworkload: {' '.join(PATH_WORKLOAD)}")
    print(f"{'path':40s} {'torch s':>9s} {'numba s':>9s} {'torch/numba':>12s}  same targets?")
    import tempfile

    from qmax import learned

    rows = []
    models_dir = tempfile.mkdtemp()  # a learned model is fitted once, then read from the cache
    for name, overrides in PATHS.items():
        c = compose_typed([*PATH_WORKLOAD, *overrides])
        env = envs.get(c.env.name)
        data = collect(env, c.dataset.size, 0)

        def model_of(cfg, env=env, data=data):
            if cfg.dynamics.name == "learned":
                generator = torch.Generator().manual_seed(cfg.seed)
                return learned.build(data, cfg.dynamics, models_dir, generator, env)
            return EquationsModel(env)

        secs, means = {}, {}
        for backend in ("numba", "torch"):
            cb = compose_typed([*PATH_WORKLOAD, *overrides, f"backend={backend}"])
            if backend == "numba":  # compile outside the timing (network.average=n: the policy
                # network of iteration i has min(i + 1, n) x 64 hidden units, a kernel each)
                warm = f"iterations={max(2, c.network.average + 1)}"
                tiny = compose_typed([*PATH_WORKLOAD, *overrides, warm, "rollout.horizon=3",
                                      "eval.steps=3", "fit.max_epochs=1"])  # fmt: skip
                run_loop(data, Settings.of(tiny), env=env, model=model_of(tiny))
            results, secs[backend] = timed(
                lambda cb=cb, data=data, env=env: run_loop(
                    data, Settings.of(cb), env=env, model=model_of(cb)
                )
            )
            means[backend] = [r.metrics["target_mean"] for r in results]
        # iteration 0 (Q_0 fitted to the rewards by each backend): later iterations may part
        # where a greedy decision is a rounding-level tie, and the runs are chaotic from there
        agree = abs(means["numba"][0] - means["torch"][0]) / max(abs(means["torch"][0]), 1e-9)
        ratio = secs["torch"] / secs["numba"]
        print(f"{name:40s} {secs['torch']:9.2f} {secs['numba']:9.2f} {ratio:11.1f}x  "
              f"iteration 0's target mean within {agree:.1e} (relative)")  # fmt: skip
        rows.append({"path": name, "overrides": list(overrides), **{f"{k}_s": v for k, v in secs.items()},
                     "ratio": ratio, "target_mean_rel_diff_it0": agree})  # fmt: skip
    rows.append({"learned_state_step": learned_state_step_costs()})
    return rows


GFLOPS_FLOOR = 63.0  # float32 GFLOP/s of one AVX2 core at MKL-like throughput: the cost floor


def learned_state_step_costs(rows: int = 19_000, horizon: int = 100) -> list[dict]:
    """CPU microseconds per state-step of the learned rollouts, compiled and torch, for the
    mean of 5 members, one member and a random member per step (cart-pole's 5-64-64-4 SiLU
    members, 20k rows, a balancing policy, ``rows`` start states x ``horizon`` steps; the
    state-steps counted on the mean), beside the floor: the members' and the Q-network's
    multiply-adds at :data:`GFLOPS_FLOOR`."""
    import tempfile

    from qmax import learned
    from qmax.backends import rollout_values as values
    from qmax.evaluate import episode_lengths

    w = workload("cartpole", False)
    env, data, net = setup(w)
    c = compose_typed(["dynamics=learned"])
    model = learned.build(data, c.dynamics, tempfile.mkdtemp(), torch.Generator(), env)
    s_0 = data.s_tp1[~data.terminal_t][:rows]
    print(f"\nlearned rollouts per state-step ({len(s_0)} rows x K = {horizon}, a balancing "
          f"policy, one thread), against the floor (multiply-adds at {GFLOPS_FLOOR:.0f} GFLOP/s)")  # fmt: skip
    print(
        f"{'ensemble':22s} {'compiled us':>12s} {'torch us':>9s} {'torch/comp':>11s} {'floor us':>9s}"
    )
    out = []
    step_use = dataclasses.replace(model.use, members_use="random_step")
    cases = {  # name: (members, use); a random member per step computes every member's output
        "mean of 5 members": (5, model.use),
        "one member": (1, model.use),
        "random member/step": (5, step_use),
    }
    for name, (members, use) in cases.items():
        ens = model.ens if members == 5 else model.ens.member(0)
        gen = torch.Generator().manual_seed(0)
        m = learned.LearnedModel(ens, use, env, reward="known", generator=gen)
        steps = float(episode_lengths(net.greedy, m.mean, s_0, horizon)[0].sum())
        values(m, net, s_0[:2], 2, 0.99, "numba")  # compile
        _, t_c = timed(lambda m=m: values(m, net, s_0, horizon, 0.99, "numba"))
        _, t_t = timed(lambda m=m: values(m, net, s_0, horizon, 0.99, "torch"))
        sizes = (ens.weights[0].shape[1], *(x.shape[2] for x in ens.weights))
        q = env.n_actions * ((env.state_dim + 1) * 64 + 64)  # the greedy pass, every action
        flop = 2 * (members * sum(a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True)) + q)
        floor = flop / (GFLOPS_FLOOR * 1e3)  # us
        c_us, t_us = t_c / steps * 1e6, t_t / steps * 1e6
        print(f"{name:22s} {c_us:12.3f} {t_us:9.3f} {t_us / c_us:10.1f}x {floor:9.3f}"
              f"   ({flop / 1e3:.1f} kFLOP per state-step)")  # fmt: skip
        out.append({"ensemble": name, "members": members, "compiled_us": c_us, "torch_us": t_us, "floor_us": floor,
                    "kflop": flop / 1e3, "state_steps": steps})  # fmt: skip
    return out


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
        from qmax import learned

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
        from qmax.backends import survival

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
            code = (f"import sys, json; sys.path.insert(0, 'src'); import bench, torch;"
                        f"torch.set_num_threads(1); print(json.dumps(bench.scaling_child("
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


# -- side by side with another checkout ------------------------------------------------------------
AGAINST_PHASES = ("rollout", "probe", "eval", "fit_epoch")


def speed_child(code_dir: str, shared_file: str) -> dict:
    """The per-iteration phases of the paper's workload on ``code_dir``'s qmax package, with the
    dataset, policy network and targets from ``shared_file`` (the same for every checkout). Only
    functions that every version has are called: ``greedy_rollout_values``,
    ``evaluate_greedy``, ``fit``."""
    for name in [m for m in sys.modules if m == "qmax" or m.startswith("qmax.")]:
        del sys.modules[name]
    sys.path.insert(0, str(Path(code_dir) / "src"))
    import qmax
    from qmax import envs as e
    from qmax import fit as f
    from qmax import networks as n

    try:  # this layout: the compiled-or-torch choice in qmax.backends
        from qmax import backends

        def rollouts(model, net, s, roll, backend, floor=None):
            return backends.rollout_values(model, net, s, roll.horizon, roll.gamma, backend, floor)

        evaluate_greedy = backends.evaluate
    except ImportError:  # older checkouts: qmax.experiment
        from qmax import experiment

        rollouts, evaluate_greedy = experiment.greedy_rollout_values, experiment.evaluate_greedy

    assert Path(qmax.__file__).resolve().is_relative_to(Path(code_dir).resolve()), qmax.__file__
    shared = torch.load(shared_file)
    env = e.get("cartpole")
    net = n.QNetwork((64,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    net.flat.copy_(shared["flat"])
    model = e.EquationsModel(env)
    roll = SimpleNamespace(horizon=500, gamma=0.99)
    rollouts(model, net, shared["s_next"][:2], roll, "numba")  # compile
    evaluate_greedy(env, net, shared["start"][:2], 2, "numba")
    t = {}
    _, t["rollout"] = timed(lambda: rollouts(model, net, shared["s_next"], roll, "numba"))
    _, t["probe"] = timed(lambda: rollouts(model, net, shared["probe_next"], roll, "numba"))
    _, t["eval"] = timed(lambda: evaluate_greedy(env, net, shared["start"], 5000, "numba"))
    g = torch.Generator().manual_seed(0)
    xs, ys = shared["x"], shared["y"]
    fit_args = dict(**ADAM, batch_size=BATCH, patience=10**6, generator=g, backend="numba")
    f.fit(net, xs[:200], ys[:200], xs[200:300], ys[200:300], max_epochs=1, **fit_args)  # compile
    n_tr = int(0.7 * len(xs))
    _, t_fit = timed(lambda: f.fit(net, xs[:n_tr], ys[:n_tr], xs[n_tr:], ys[n_tr:],
                                   max_epochs=30, **fit_args))  # fmt: skip
    t["fit_epoch"] = t_fit / 30
    if "learned" in shared:
        t.update(learned_phases(shared["learned"], env, rollouts, roll))
    return t


LEARNED_PHASES = ("l_rollout", "l_rollout_max", "l_probe_max", "l_survival")


def learned_phases(ls: dict, env, rollouts, roll) -> dict:
    """The learned model's phases of a max-mode iteration on the importing checkout's qmax:
    the fitted ensemble (``dynamics=learned``, ``members_use=mean``) rolled out by the run's
    policy from the data's and the probe's next states, without and with max mode's floor (the
    run's running max), and ``model_survival``'s episodes on the ensemble mean. Only what every
    version has: ``learned.Ensemble.from_state``, ``LearnedModel``, ``UseSettings``, and the
    rollouts / episodes entry points of its layout."""
    from qmax import learned
    from qmax import networks as n

    try:
        from qmax.backends import survival
    except ImportError:
        from qmax.experiment import model_survival as survival
    ens = learned.Ensemble.from_state(ls["ensemble"])
    use = learned.UseSettings(members_use="mean", pessimism="none", penalty=0.0, error_horizon=20)
    model = learned.LearnedModel(ens, use, env, reward="known", generator=torch.Generator())
    net = n.QNetwork((64,), "relu", torch.Generator(), state_dim=4, n_actions=2)
    net.flat.copy_(ls["flat"])
    rollouts(model, net, ls["s_next"][:2], roll, "numba")  # compile
    t = {}
    _, t["l_rollout"] = timed(lambda: rollouts(model, net, ls["s_next"], roll, "numba"))
    _, t["l_rollout_max"] = timed(
        lambda: rollouts(model, net, ls["s_next"], roll, "numba", ls["floor"])
    )
    _, t["l_probe_max"] = timed(
        lambda: rollouts(model, net, ls["probe_next"], roll, "numba", ls["probe_floor"])
    )
    survival(env, model, net, ls["starts"][:2], 2, "numba")  # compile
    _, t["l_survival"] = timed(
        lambda: survival(env, model, net, ls["starts"], ls["survival_steps"], "numba")
    )
    return t


LEARNED_RUN = ("dynamics=learned", "mode=max", "eval.survival=false")
LEARNED_ITERATIONS = 8  # the learned phases start where a max-mode run's 9th iteration does


def learned_state(data) -> dict:
    """The inputs of the learned phases, from a real run on this checkout: ``dynamics=learned``
    (5 members, the env's known reward and termination, ``members_use=mean``), ``mode=max``, the
    paper's workload (``data``: 20k rows, K = 500), :data:`LEARNED_ITERATIONS` iterations; the
    ensemble, the policy network of the next iteration, its rollouts' start states (the data's
    and the probe's live next states) and floors (the running max), the data's episode starts.
    Cached in ``data/cache/bench`` (a few minutes to make)."""
    import tempfile

    from qmax import learned

    path = ROOT / "data" / "cache" / "bench" / f"learned_max_{len(data)}_{LEARNED_ITERATIONS}.pt"
    if path.exists():
        return torch.load(path, weights_only=True)
    env = envs.get("cartpole")
    c = compose_typed([*LEARNED_RUN, f"iterations={LEARNED_ITERATIONS + 1}"])
    model = learned.build(
        data, c.dynamics, tempfile.mkdtemp(), torch.Generator().manual_seed(0), env
    )
    states = []
    s = Settings.of(c)
    run_loop(data, s, env=env, model=model, on_iteration=lambda r, st: states.append(st))
    states = [st for st in states if st is not None]  # None: after the last iteration
    last = states[-1]  # continues at iteration LEARNED_ITERATIONS
    # the loop's rows: the fitted transitions and the probe's (as qmax.loop.loop builds them)
    from qmax.loop.rows import fit_rows

    fr = fit_rows(data, model, env.n_actions, all_actions=s.all_actions,
                  val_fraction=s.fit.val_fraction, generator=torch.Generator().manual_seed(s.seed),
                  normalize=s.network.normalize, gamma=s.gamma, head=s.network.head)  # fmt: skip
    probe = probe_transitions(model, env.probe.states(s.eval.probe_points), env.n_actions)
    live, p_live = ~fr.rows.terminal_t, ~probe.terminal_t
    out = {
        "ensemble": model.ens.state(), "flat": last.q_flat.clone(),
        "s_next": fr.rows.s_tp1[live].clone(), "floor": last.m_data[live].clone(),
        "probe_next": probe.s_tp1[p_live].clone(), "probe_floor": last.m_probe[p_live].clone(),
        "starts": data.s_t[episode_starts(data)].clone(), "survival_steps": s.eval.steps,
        "fit_epochs": float(sum(st.fit.epochs for st in states) / len(states)),
    }  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, path)
    return out


def bench_against(other: Path, rounds: int = 2, with_learned: bool = False) -> dict:
    """The paper iteration's phases on this checkout and on ``other``, alternating, in fresh
    processes on the same inputs; the ratios other / this."""
    import tempfile

    w = workload("cartpole", False)
    env, data, net = setup(w)
    live = ~data.terminal_t
    nxt, term = probe_next(env, env.probe.states(w["probe"]))
    y = data.r_t.float() + 50.0 * torch.rand(len(data), generator=torch.Generator().manual_seed(1))
    shared = {"flat": net.flat.clone(), "s_next": data.s_tp1[live].clone(),
              "probe_next": nxt[~term].clone(), "x": inputs(data.s_t, data.a_t), "y": y,
              "start": env.reset_states(w["episodes"], torch.Generator().manual_seed(0))}  # fmt: skip
    phases = AGAINST_PHASES
    if with_learned:
        shared["learned"] = learned_state(data)
        phases = (*AGAINST_PHASES, *LEARNED_PHASES)
    times = {"this": [], "other": []}
    with tempfile.TemporaryDirectory() as tmp:
        shared_file = str(Path(tmp) / "shared.pt")
        torch.save(shared, shared_file)
        for _ in range(rounds):
            for label, code_dir in (("other", other), ("this", ROOT)):
                code = (f"import sys, json; sys.path.insert(0, {str(ROOT / 'src')!r}); import bench,"
                        f" torch; torch.set_num_threads(1); print(json.dumps(bench.speed_child("
                        f"{str(code_dir)!r}, {shared_file!r})))")  # fmt: skip
                out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True, cwd=code_dir)  # fmt: skip
                times[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
    best = {k: {p: min(r[p] for r in v) for p in phases} for k, v in times.items()}
    rev = subprocess.run(["git", "-C", str(other), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True).stdout.strip()  # fmt: skip
    print(f"\n===== this checkout against {other} ({rev or 'not a git checkout'}) =====")
    print(
        f"the paper's iteration, a balancing policy, CPU seconds (best of {rounds}, fresh processes)"
    )
    print(f"{'phase':34s} {'other':>9s} {'this':>9s} {'other/this':>11s}")
    names = {"rollout": "rollouts, data (19k rows x K=500)", "probe": "rollouts, probe (20k rows)",
             "eval": "evaluation (1,000 x 5,000)", "fit_epoch": "fit epoch (14k rows)"}  # fmt: skip
    for p in AGAINST_PHASES:
        o, t = best["other"][p], best["this"][p]
        print(f"{names[p]:34s} {o:9.4f} {t:9.4f} {o / t:10.2f}x")
    result = {"other": str(other), "rev": rev, "times": times, "best": best}
    if with_learned:
        result["learned"] = learned_iteration_table(best, shared["learned"])
    return result


def learned_iteration_table(best: dict, ls: dict) -> dict:
    """The learned phases side by side, and a whole learned max-mode iteration: its rollouts on
    the model (data and probe, with the floor), ``model_survival``, and what it computes on the
    equations as the paper's iteration does (``policy_value_true``: the data's rollouts on the
    equations; the simulator's evaluation; the fit at the run's mean epochs)."""
    epochs = ls["fit_epochs"]
    names = {"l_rollout": "learned rollouts, data, no floor", "l_rollout_max":
             "learned rollouts, data, max floor", "l_probe_max": "learned rollouts, probe, max floor",
             "l_survival": f"model_survival ({len(ls['starts'])} x {ls['survival_steps']})"}  # fmt: skip
    print(f"\nthe learned model (cart-pole, {len(ls['s_next'])} + {len(ls['probe_next'])} rows x "
          f"K = 500, 5 members, members_use=mean, a max-mode run's policy and running max)")  # fmt: skip
    for p in LEARNED_PHASES:
        o, t = best["other"][p], best["this"][p]
        print(f"{names[p]:34s} {o:9.4f} {t:9.4f} {o / t:10.2f}x")
    iteration = {}
    for side in ("other", "this"):
        b = best[side]
        iteration[side] = (b["l_rollout_max"] + b["l_probe_max"] + b["l_survival"] + b["rollout"]
                           + b["eval"] + epochs * b["fit_epoch"])  # fmt: skip
    o, t = iteration["other"], iteration["this"]
    print(f"{'a learned max-mode iteration':34s} {o:9.4f} {t:9.4f} {o / t:10.2f}x"
          f"   (with policy_value_true, evaluation, {epochs:.0f} fit epochs)")  # fmt: skip
    return {"iteration": iteration, "ratio": o / t, "fit_epochs": epochs}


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
