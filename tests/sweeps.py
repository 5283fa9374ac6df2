"""What the subprocess tests share: `src/main.py` started as a user would start it, the sweep
arguments into a store of the test's own, kill-after-a-line, and read access to the store
(tests/test_sweep.py, test_claims.py, test_reliability.py and the cluster and server tests)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from mlflow.entities import ViewType
from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = "qmax-cartpole"
SMOKE = ["experiment=smoke"]  # 3 iterations; eval: 20 episodes of 200 steps from seed 0
SMOKE_ITERATIONS, SMOKE_EPISODES, SMOKE_STEPS, SMOKE_PROBE = 3, 20, 200, 101
# Long enough to be killed mid-run after the "iter   2/" line, short enough for a test.
LONG = ["experiment=smoke", "iterations=8", "fit.max_epochs=100", "fit.patience=100"]
LONG_ITERATIONS = 8
CORE = [
    "target_mean", "policy_value", "fit_train_mse", "fit_val_mse", "fit_epochs",
    "fit_best_epoch", "success_rate", "mean_episode_length", "action_gap_median",
    "action_gap_over_rmse",
    "time_fit_s", "time_rollout_s", "time_eval_s", "time_iteration_s",
]  # fmt: skip
NAMES = [f"experiment=smoke,mode={m},seed={s}" for m in ("baseline", "max") for s in (0, 1)]


def env(**extra: str) -> dict[str, str]:
    e = {**os.environ, "PYTHONUNBUFFERED": "1", "HYDRA_FULL_ERROR": "0", **extra}
    if "MLFLOW_TRACKING_URI" not in extra:
        e.pop("MLFLOW_TRACKING_URI", None)
    return e


def uri_of(folder: Path) -> str:
    return f"sqlite:///{folder / 'mlflow.db'}"


def start(args: list[str], **extra_env: str) -> subprocess.Popen:
    """`python src/main.py ARGS` from the project root, stdout and stderr merged."""
    return subprocess.Popen(
        [sys.executable, "src/main.py", *args],
        cwd=ROOT,
        env=env(**extra_env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def main(args: list[str], **extra_env: str) -> tuple[int, str]:
    return finish(start(args, **extra_env))


def sweep_args(folder: Path, experiment: str, *overrides: str) -> list[str]:
    """A multirun into the store in ``folder``, MLflow experiment ``experiment``; the basic
    launcher (its jobs one after another in the one process: a joblib worker would import torch
    and MLflow again; the launchers themselves are the ``sweeps`` fixture's)."""
    return [
        "-m", *overrides, "hydra/launcher=basic", f"tracking.uri={uri_of(folder)}",
        f"tracking.experiment={experiment}",
        f"hydra.sweep.dir={folder / experiment}", f"dataset.cache_dir={folder / 'cache'}",
    ]  # fmt: skip


def kill_after(args: list[str], line: str, sig: int) -> tuple[int, str, bool]:
    """Run `src/main.py ARGS`, send ``sig`` when ``line`` appears; (rc, output, sent)."""
    proc = start(args)
    out, sent = [], False
    for text in proc.stdout:
        out.append(text)
        if line in text and not sent:
            os.kill(proc.pid, sig)
            sent = True
            if sig == signal.SIGKILL:
                break
    rest, _ = proc.communicate(timeout=120)
    return proc.returncode, "".join(out) + rest, sent


class Store:
    """Read access to one MLflow experiment (the tests' view; the code under test only writes)."""

    def __init__(self, folder: Path, experiment: str = EXPERIMENT):
        self.client = MlflowClient(tracking_uri=uri_of(folder))
        self.experiment = experiment

    def runs(self) -> list:
        exp = self.client.get_experiment_by_name(self.experiment)
        if exp is None:
            return []
        return self.client.search_runs([exp.experiment_id], run_view_type=ViewType.ALL)

    def by_name(self) -> dict:
        runs = self.runs()
        named = {r.info.run_name: r for r in runs}
        assert len(named) == len(runs), "two runs with one name"
        return named

    def history(self, run_id: str) -> dict[str, list[tuple[int, float]]]:
        run = self.client.get_run(run_id)
        return {
            key: sorted((m.step, m.value) for m in self.client.get_metric_history(run_id, key))
            for key in run.data.metrics
        }

    def timestamps(self, run_id: str) -> dict[int, set[int]]:
        out: dict[int, set[int]] = {}
        for key in self.client.get_run(run_id).data.metrics:
            for m in self.client.get_metric_history(run_id, key):
                out.setdefault(m.step, set()).add(m.timestamp)
        return out

    def load(self, run_id: str, path: str, tmp: Path):
        local = self.client.download_artifacts(run_id, path, str(tmp))
        if path.endswith(".npz"):
            with np.load(local) as f:
                return {k: f[k] for k in f.files}
        return torch.load(local, weights_only=True)


def without_time(history: dict) -> dict:
    return {k: v for k, v in history.items() if not k.startswith("time_")}
