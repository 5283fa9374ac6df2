"""Every config path on both backends, whole iterations, and the learned model's cost per
state-step against its floor (``python src/bench.py --paths``)."""

from __future__ import annotations

import dataclasses

import torch

from benchmarks.common import compose_typed, setup, timed, workload
from qmax import envs
from qmax.data import collect
from qmax.loop import Settings, run_loop
from qmax.models import EquationsModel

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
    # the learned ensemble (qmax.compiled.learned: rollouts and model_survival compiled); its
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

    from qmax.models import learned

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

    from qmax.method.backends import rollout_values as values
    from qmax.method.evaluate import episode_lengths
    from qmax.models import learned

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
