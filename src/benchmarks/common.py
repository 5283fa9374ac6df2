"""What every suite shares: the workload of an environment's protocol (composed from conf/), its
dataset and starting network, CPU-second timing, and the reference side (:mod:`qmax.reference`,
with a state-step count)."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from qmax import envs, reference
from qmax.data import collect
from qmax.experiment.config import QmaxConfig, typed
from qmax.loop import Settings, run_loop
from qmax.method.networks import QNetwork
from qmax.models import EquationsModel

ROOT = Path(__file__).resolve().parents[2]  # the checkout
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


# -- the reference: qmax.reference, the method in plain PyTorch, as a user would first write it --
def ref_from(ours: QNetwork) -> reference.QNet:
    return reference.QNet.of(ours)


def ref_fit(model, x_tr, y_tr, x_va, y_va, patience, max_epochs, seed):
    return reference.fit_split(
        model, x_tr, y_tr, x_va, y_va, patience, max_epochs, BATCH, ADAM["lr"], seed
    )


def ref_rollout(env, policy, s, horizon, gamma, counter=None):
    count = None if counter is None else lambda n: counter.__setitem__(0, counter[0] + n)
    return reference.rollout_values(env, policy, s, horizon, gamma, on_step=count)


def ref_evaluate(env, policy, start, steps, counter=None):
    count = None if counter is None else lambda n: counter.__setitem__(0, counter[0] + n)
    success, lengths = reference.evaluate(env, policy, start, steps, on_step=count)
    return success, float(lengths.double().mean())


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
