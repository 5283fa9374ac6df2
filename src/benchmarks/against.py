"""This checkout against another, side by side in fresh processes on the same inputs
(``python src/bench.py --against CHECKOUT [--learned]``); the children run the other checkout's
code, whose modules may live elsewhere."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import torch

from benchmarks.common import ADAM, BATCH, ROOT, compose_typed, probe_next, setup, timed, workload
from qmax import envs
from qmax.data import episode_starts
from qmax.loop import Settings, run_loop
from qmax.loop.rows import probe_transitions
from qmax.method.networks import inputs

# -- side by side with another checkout ------------------------------------------------------------
AGAINST_PHASES = ("rollout", "probe", "eval", "fit_epoch")


def _module(*names: str):
    """The first of the modules ``names`` that this checkout has (the benchmark runs other
    checkouts' code, whose modules lived elsewhere: ``qmax.fit`` before ``qmax.method.fit``)."""
    for name in names:
        try:
            return importlib.import_module(name)
        except ModuleNotFoundError:
            continue
    raise ImportError(f"none of {names} in this checkout")


def _equations_model(envs_module):
    """The equations model class of this checkout (``qmax.models``, earlier ``qmax.envs``)."""
    cls = getattr(envs_module, "EquationsModel", None)
    return cls if cls is not None else _module("qmax.models").EquationsModel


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

    f = _module("qmax.method.fit", "qmax.fit")
    n = _module("qmax.method.networks", "qmax.networks")
    try:  # the compiled-or-torch choice in backends (qmax.method.backends, earlier qmax.backends)
        backends = _module("qmax.method.backends", "qmax.backends")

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
    model = _equations_model(e)(env)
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
    n = _module("qmax.method.networks", "qmax.networks")
    learned = _module("qmax.models.learned", "qmax.learned")
    try:
        survival = _module("qmax.method.backends", "qmax.backends").survival
    except (ImportError, AttributeError):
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
    try:  # the digest that tells a repeated policy (checkouts that reuse its work)
        digest = _module("qmax.loop.reuse").policy_digest
        _, t["digest"] = timed(lambda: digest(net))
    except ImportError:
        t["digest"] = None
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

    from qmax.models import learned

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
        "patience": s.fit.patience,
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
                code = (f"import sys, json; sys.path.insert(0, {str(ROOT / 'src')!r}); import torch;"
                        f" from benchmarks import against; torch.set_num_threads(1); "
                        f"print(json.dumps(against.speed_child("
                        f"{str(code_dir)!r}, {shared_file!r})))")  # fmt: skip
                out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                     check=True, cwd=code_dir)  # fmt: skip
                times[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
    best = {k: {p: min(r[p] for r in v) for p in phases} for k, v in times.items()}
    for k, v in times.items():  # the policy digest: only where the checkout has one
        digests = [r["digest"] for r in v if r.get("digest") is not None]
        best[k]["digest"] = min(digests) if digests else None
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
    # an iteration whose policy is the previous one to the bit (a fit that kept its warm start:
    # it stops after `patience` epochs): where the checkout reuses that policy's work
    # (qmax.loop.reuse), only the fit and the policy's digest remain
    patience = ls.get("patience", 50)
    repeat = {
        side: (best[side]["fit_epoch"] * patience + best[side]["digest"])
        if best[side].get("digest") is not None
        else iteration[side] - epochs * best[side]["fit_epoch"] + patience * best[side]["fit_epoch"]
        for side in ("other", "this")
    }
    ro, rt = repeat["other"], repeat["this"]
    print(f"{'... its policy repeated':34s} {ro:9.4f} {rt:9.4f} {ro / rt:10.2f}x"
          f"   ({patience} fit epochs; the work of an unchanged policy reused where the checkout "
          "does)")  # fmt: skip
    return {"iteration": iteration, "ratio": o / t, "fit_epochs": epochs,
            "repeated": repeat, "repeated_ratio": ro / rt}  # fmt: skip
