"""Is a pendulum policy that holds the pendulum still off the top a fixed point of one step of
policy improvement on the equations, or does the improvement hold it upright?

For a finished run's selected controller ``pi`` (its sweep folder and seed): near the top, still
(angle -0.3 .. 0.3 rad, velocity 0), ``pi``'s candidate and value ``Q^pi(s, pi(s))`` against the
best candidate's, ``Q^pi(s, a) = R(s, a, s') + gamma V^pi_K(s')`` with the run's horizon ``K``
and discount on the equations; then ``pi`` and its one-step improvement
``argmax_a Q^pi(s, a)`` (every state-step: 21 candidates, each followed by ``pi`` for ``K - 1``
steps) play 20 episodes of 200 steps on the equations from seeded reset states. Printed per
policy: (success: upright and still in each of the last 50 states, mean return, the median
episode's largest |angle| over the last 50 states).

    python docs/results/continuous/improvement_probe.py sqlite:///STORE/mlflow.db \\
        STORE/multirun/pendulum-random-offline-eq 4
"""

import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import analysis, envs  # noqa: E402
from qmax.analysis.sweep_table import sweep_runs  # noqa: E402
from qmax.interop import export  # noqa: E402

uri, sweep, seed = sys.argv[1], str(Path(sys.argv[2]).resolve()), sys.argv[3]
client = analysis.open_store(uri)
runs = [
    r for r in sweep_runs(client, sweep)
    if str(r.data.tags.get("seed", r.data.params.get("seed"))) == seed
]  # fmt: skip
run = runs[0]
p = run.data.params
H, gamma = int(p["rollout.horizon"]), float(p["rollout.gamma"])
ctrl = export.script(export.from_run(client, run.info.run_id))
env = envs.GRIDDED["pendulum"]
A = len(env.action_values)
print("seed", seed, "selected iteration", ctrl.iteration, "K", H, "gamma", gamma)


def obs(s):
    return torch.stack([torch.cos(s[:, 0]), torch.sin(s[:, 0]), s[:, 1]], 1).float()


def pi(s):
    with torch.no_grad():
        return ctrl.action_index(obs(s)).long()


def value(s, steps):
    v = torch.zeros(len(s), dtype=torch.float64)
    disc = 1.0
    for _ in range(steps):
        a = pi(s)
        s2 = env.step(s, a)
        v += disc * env.reward(s, a, s2)
        disc *= gamma
        s = s2
    return v


def q_all(s, steps):
    n = len(s)
    ss = s.repeat_interleave(A, 0)
    aa = torch.arange(A).repeat(n)
    s2 = env.step(ss, aa)
    r = env.reward(ss, aa, s2)
    return (r + gamma * value(s2, steps - 1)).view(n, A)


th = torch.linspace(-0.3, 0.3, 13, dtype=torch.float64)
s = torch.stack([th, torch.zeros_like(th)], 1)
q = q_all(s, H)
vals = np.array(env.action_values)
for i in range(len(th)):
    a_pi, a_best = int(pi(s[i : i + 1])), int(q[i].argmax())
    print(
        f"th {th[i]:+.3f}: pi {vals[a_pi]:+.1f} Q {q[i, a_pi]:.3f} | best {vals[a_best]:+.1f} "
        f"Q {q[i, a_best]:.3f} gap {q[i, a_best] - q[i, a_pi]:.4f}"
    )


def play(policy, n=20, T=200):
    g = torch.Generator().manual_seed(12345)
    s = env.reset_states(n, g)
    hist, ret = [], torch.zeros(n, dtype=torch.float64)
    for _ in range(T):
        a = policy(s)
        s2 = env.step(s, a)
        ret += env.reward(s, a, s2)
        s = s2
        hist.append(s)
    last = torch.stack(hist[-env.settle_steps :])  # (50, n, 2)
    ok = env.settled(last.reshape(-1, 2)).view(env.settle_steps, n).all(0)
    return float(ok.float().mean()), float(ret.mean()), float(last[:, :, 0].abs().amax(0).median())


t0 = time.time()
print("pi:", play(pi), flush=True)
print(f"one-step improvement (K={H}):", play(lambda s: q_all(s, H).argmax(1)),
      f"{time.time() - t0:.0f}s")  # fmt: skip
