"""Where does a learned-model run's pendulum controller hold the pendulum: on the learned model it
was planned on, and on the true equations?

For a finished run (its sweep folder and seed; the selected iteration, or ``--iteration``), the
controller plays 100 episodes of 200 steps from seeded reset states twice: on the run's learned
model (its point prediction, rebuilt from the dataset cache as the run built it) and on the
equations. Printed per dynamics: success (upright and still in each of the last 50 states), the
mean return, the median episode's largest |angle| and its mean signed angle over the last 50
states. Then, along the equations' episodes, the model's one-step error in the last 50 states:
the median |angle| and |velocity| error of its prediction of the equations' next state. Last, at
the state where the controller holds the pendulum on the model (the mean of the last states),
``Q^pi(s, a)`` of every candidate on the model (the candidate for one step, then the controller
for the run's horizon less one, discounted as the run): is one step of policy improvement there
still the controller's own choice?

    python docs/results/continuous/model_hold_probe.py sqlite:///STORE/mlflow.db \\
        STORE/multirun/pendulum-random-actor-acting-learned-b 2 dataset.cache_dir=STORE/cache
"""

import argparse
import os
import sys
from pathlib import Path

import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT / "src"))

from benchmarks.common import compose_typed  # noqa: E402
from qmax import analysis  # noqa: E402
from qmax.analysis.sweep_table import sweep_runs  # noqa: E402
from qmax.data import sources  # noqa: E402
from qmax.interop import export  # noqa: E402
from qmax.models import builders  # noqa: E402

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("uri")
ap.add_argument("sweep")
ap.add_argument("seed")
ap.add_argument("overrides", nargs="*", help="more overrides, e.g. dataset.cache_dir=STORE/cache")
ap.add_argument("--iteration", type=int, default=None)
args = ap.parse_args()

client = analysis.open_store(args.uri)
run = next(
    r for r in sweep_runs(client, str(Path(args.sweep).resolve()))
    if str(r.data.tags.get("seed", r.data.params.get("seed"))) == args.seed
)  # fmt: skip
c = compose_typed([*run.info.run_name.split(","), *args.overrides])
prep = sources.prepare(sources.Request.of(c))
env = prep.env
model = builders.build(c.dynamics, env, prep.load(), c.dataset.cache_dir, c.seed).mean
ctrl = export.script(export.from_run(client, run.info.run_id, args.iteration))
print(f"seed {args.seed} iteration {ctrl.iteration} dynamics {c.dynamics.name}")


def obs(s):
    return torch.stack([torch.cos(s[:, 0]), torch.sin(s[:, 0]), s[:, 1]], 1).float()


def u(s):
    """The controller's real candidate index (an actor's) or its greedy candidate."""
    with torch.no_grad():
        o = obs(s)
        if ctrl.actor:
            return ctrl.actor_index(ctrl.states(o)).double()
        return ctrl.action_index(o).double()


def equations(s, a):
    return env.step(s, a)


def learned(s, a):
    return model(s, a).s_tp1


def wrap(x):
    return torch.remainder(x + torch.pi, 2 * torch.pi) - torch.pi


def play(step, n=100, T=200):
    g = torch.Generator().manual_seed(12345)
    s = env.reset_states(n, g)
    hist, ret = [], torch.zeros(n, dtype=torch.float64)
    for _ in range(T):
        a = u(s)
        s2 = step(s, a)
        s2 = torch.stack([wrap(s2[:, 0]), s2[:, 1]], 1)
        ret += env.reward(s, a, s2)
        hist.append((s, a))
        s = s2
    last = torch.stack([h[0] for h in hist[-env.settle_steps :]])  # (50, n, 2)
    ok = env.settled(last.reshape(-1, 2)).view(env.settle_steps, n).all(0)
    angle = last[:, :, 0]
    print(
        f"  success {float(ok.float().mean()):.3f}  mean return {float(ret.mean()):.1f}  "
        f"max |angle| (median episode) {float(angle.abs().amax(0).median()):.3f}  "
        f"mean angle {float(angle.mean()):+.3f}"
    )
    return hist


print("on the learned model:")
play_hist = play(learned)
print("on the equations:")
hist = play(equations)
s = torch.cat([h[0] for h in hist[-env.settle_steps :]])
a = torch.cat([h[1] for h in hist[-env.settle_steps :]])
err = (learned(s, a) - equations(s, a)).abs()
print(
    f"the model's one-step error on the equations' last 50 states: |angle| median "
    f"{float(err[:, 0].median()):.2e}, |velocity| median {float(err[:, 1].median()):.2e}"
)


hold = (
    torch.stack([h[0] for h in play_hist[-env.settle_steps :]]).reshape(-1, 2).mean(0, keepdim=True)
)
K, gamma = c.rollout.horizon, c.rollout.gamma
A = len(env.action_values)
ss, aa = hold.repeat(A, 1), torch.arange(A, dtype=torch.float64)
s2 = learned(ss, aa)
q = env.reward(ss, aa, s2)
disc, x = gamma, s2
for _ in range(K - 1):
    a = u(x)
    x2 = learned(x, a)
    q += disc * env.reward(x, a, x2)
    disc *= gamma
    x = x2
own = float(u(hold))
best = int(q.argmax())
print(
    f"at the model's hold (angle {float(hold[0, 0]):+.3f}, velocity {float(hold[0, 1]):+.3f}): the "
    f"controller's index {own:.2f} (torque {float(ctrl.box_at(torch.tensor([own]).float())):+.3f}); "
    f"the best candidate {best} ({env.action_values[best]:+.1f}), Q gap over the candidates "
    f"nearest the controller's: {float(q[best] - q[round(own)]):.4f}"
)
print("Q^pi(hold, a), a = 0 .. 20:", " ".join(f"{float(v):.3f}" for v in q))
