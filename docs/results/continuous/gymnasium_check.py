"""The study's controllers in Gymnasium itself: for every run of a sweep folder, its selected
iteration (the highest ``policy_value``, ties to the earliest: the run's own selection; or of
``--select-by``'s metric) exported
as a controller (``qmax.interop.export``: it emits the box action), played in ``Pendulum-v1`` or
``MountainCarContinuous-v0`` from reset seeds 0..N-1. Prints, per run, the mean return and the
success by the study's criterion on Gymnasium's own states (the pendulum: upright and still,
|angle| < 0.1 rad and |velocity| < 0.5 rad/s, in each of the last 50 of 200 steps; the car: the
goal within 999 steps), beside the success the run logged (1,000 episodes on the equations);
for the pendulum also the median over the episodes of the largest |angle| and |velocity| of the
last 50 states (the criterion's 0.1 and 0.5).

    python docs/results/continuous/gymnasium_check.py --tracking-uri sqlite:///STORE/mlflow.db \\
        --sweep STORE/multirun/pendulum-random-offline-eq [--episodes 100]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

import gymnasium
import numpy as np
import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
sys.path.insert(0, str(Path(__file__).resolve().parents[3] / "src"))

from qmax import analysis, envs  # noqa: E402
from qmax.analysis.sweep_table import sweep_runs  # noqa: E402
from qmax.interop import export  # noqa: E402


def play(controller, env_name: str, episodes: int) -> tuple[float, float, float, float]:
    """``(mean return, success rate, median max |angle|, median max |velocity|)`` of
    ``controller`` over Gymnasium episodes from reset seeds ``0..episodes-1`` (the last two over
    the last 50 states; NaN for the car)."""
    env = envs.GRIDDED[env_name]
    genv = gymnasium.make(env.gym_id)
    returns, successes, angles, velocities = [], [], [], []
    for seed in range(episodes):
        obs, _ = genv.reset(seed=seed)
        total, states, done, terminated = 0.0, [], False, False
        while not done:
            with torch.no_grad():
                box = controller(torch.from_numpy(np.asarray(obs, np.float32)[None]))[0]
            obs, reward, terminated, truncated, _ = genv.step(box.numpy())
            total += float(reward)
            states.append(env.get_state(genv.unwrapped))
            done = terminated or truncated
        returns.append(total)
        if env.success == "upright":
            last = np.stack(states[-env.settle_steps :])
            successes.append(bool(env.settled(torch.from_numpy(last)).all()) and len(states) == 200)
            angles.append(np.abs(last[:, 0]).max())  # the view's angle: wrapped into [-pi, pi)
            velocities.append(np.abs(last[:, 1]).max())
        else:  # the goal: Gymnasium terminates there
            successes.append(bool(terminated))
    genv.close()
    med = lambda v: float(np.median(v)) if v else math.nan  # noqa: E731
    return float(np.mean(returns)), float(np.mean(successes)), med(angles), med(velocities)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tracking-uri", required=True)
    p.add_argument("--sweep", required=True, help="a sweep folder (hydra.sweep.dir)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument(
        "--select-by", default="policy_value", choices=analysis.SELECT_BY,
        help="the metric whose highest iteration is played (ties to the earliest)",
    )  # fmt: skip
    args = p.parse_args(argv)
    client = analysis.open_store(args.tracking_uri)
    runs = sorted(sweep_runs(client, str(Path(args.sweep).resolve())), key=analysis_seed)
    print(f"{'seed':>4} {'iteration':>9} {'logged success':>14} {'Gymnasium success':>17} "
          f"{'mean return':>11} {'max |angle|':>11} {'max |velocity|':>14}")  # fmt: skip
    for run in runs:
        if run.info.status != "FINISHED":
            continue
        controller = export.script(
            export.from_run(client, run.info.run_id, select_by=args.select_by)
        )
        env_name = run.data.params["env.name"]
        mean_return, success, angle, velocity = play(controller, env_name, args.episodes)
        logged = client.get_metric_history(run.info.run_id, "success_rate")
        by_step = {m.step: m.value for m in logged}
        print(
            f"{run.data.tags.get('seed', '?'):>4} {controller.iteration:>9} "
            f"{by_step.get(controller.iteration, math.nan):>14.3f} {success:>17.3f} "
            f"{mean_return:>11.1f} {angle:>11.3f} {velocity:>14.3f}"
        )


def analysis_seed(run) -> int:
    return int(run.data.tags.get("seed", run.data.params.get("seed", 0)))


if __name__ == "__main__":
    main()
