"""How the actor's input and shape were chosen (``policy.actor``): actors fitted to a finished grid
run's classifier at a few iterations, each scored by ``policy_value`` on the equations beside the
classifier's own.

The run: the pendulum's random data on the equations (``experiment=offline dynamics=equations
dynamics.angles=null``), seed ``--seed`` of experiment ``--experiment``. For each iteration given,
its checkpoint (the classifier ``C_i``) labels the dataset's 20,000 states with its choice; an
actor (:class:`qmax.method.actor.Actor`) is fitted to those labels by :func:`fit_actor` (an 80/20
split, the fit's batch of 100 and patience 10, Adam at the learning rate given) and scored by
``policy_value = mean_t (r_t + 0.99 V(s_tp1))`` with 200-step rollouts on the equations. Variants:
the standardised angle or its cosine and sine; one or two hidden layers of 64.

    python docs/results/continuous/actor_design.py --tracking-uri sqlite:///STORE/mlflow.db \\
        --data STORE/cache/pendulum_random_n20000_seed0.npz --seed 4 1 2 4
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import analysis  # noqa: E402
from qmax.envs import GRIDDED  # noqa: E402
from qmax.interop import export  # noqa: E402
from qmax.method import targets  # noqa: E402
from qmax.method.actor import Actor, fit_actor  # noqa: E402
from qmax.method.rollout import rollout_values  # noqa: E402
from qmax.models.equations import EquationsModel  # noqa: E402

ENV = GRIDDED["pendulum"]
VARIANTS = (  # name, hidden layers, learning rate, the angle's cosine and sine
    ("standardised angle", (64,), 1e-2, False),
    ("standardised angle, lr 1e-3", (64,), 1e-3, False),
    ("cosine and sine", (64,), 1e-2, True),
    ("standardised angle, 64 x 64", (64, 64), 1e-3, False),
    ("cosine and sine, 64 x 64", (64, 64), 1e-2, True),
)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tracking-uri", required=True)
    p.add_argument("--experiment", default="qmax-continuous-screen")
    p.add_argument("--data", required=True, help="the dataset's cached .npz")
    p.add_argument("--seed", type=int, default=4)
    p.add_argument("iterations", type=int, nargs="+")
    args = p.parse_args(argv)
    client = analysis.open_store(args.tracking_uri)
    exp = client.get_experiment_by_name(args.experiment).experiment_id
    run = client.search_runs(
        [exp],
        "params.`dynamics.name` = 'equations' and params.`policy.distill` = 'True' and "
        f"params.seed = '{args.seed}' and params.`dataset.name` = 'random_policy' and "
        "params.`env.name` = 'pendulum'",
    )[0]
    d = np.load(args.data)
    s, s1 = torch.from_numpy(d["s_t"]).double(), torch.from_numpy(d["s_tp1"]).double()
    r, term = torch.from_numpy(d["r_t"]).double(), torch.from_numpy(d["terminal_t"])
    model = EquationsModel(ENV)
    perm = torch.randperm(len(s), generator=torch.Generator().manual_seed(0))
    train, val = perm[: int(0.8 * len(s))], perm[int(0.8 * len(s)) :]

    def value(policy) -> float:
        return targets.policy_value(r, rollout_values(model, policy, s1, 200, 0.99), term, 0.99)

    print(f"run {run.info.run_id} (seed {args.seed})")
    for it in args.iterations:
        ctrl = export.from_run(client, run.info.run_id, it)

        def classifier(x: torch.Tensor, c=ctrl) -> torch.Tensor:
            return c.q_values(x.float()).argmax(1)

        labels = classifier(s)
        print(f"iteration {it}: the classifier's policy_value {value(classifier):.1f}")
        for name, hidden, lr, periodic in VARIANTS:
            actor = Actor(hidden, "relu", torch.Generator().manual_seed(0), state_dim=2,
                          n_actions=21, periodic=ENV.periodic if periodic else (), states=s)  # fmt: skip
            x = actor.inputs(s)
            t = time.perf_counter()
            fit = fit_actor(
                actor, x[train], labels[train], x[val], labels[val], lr=lr, betas=(0.9, 0.999),
                eps=1e-8, batch_size=100, patience=10, max_epochs=1000,
                generator=torch.Generator().manual_seed(1),
            )  # fmt: skip
            print(
                f"  {name:28s} val_mse {fit.val_loss:6.2f}  policy_value {value(actor.greedy):7.1f}"
                f"  ({time.perf_counter() - t:.0f} s)"
            )


if __name__ == "__main__":
    main()
