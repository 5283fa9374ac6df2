"""One experiment run from a composed config: validate, connect, skip/resume, loop, log.

This is where the config is read (once); everything below gets plain arguments. Order matters
for the standards: the config is checked and the tracking store reached before any dataset or
network work, and an MLflow run exists only once both succeeded.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import signal
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

import qmax
from qmax import cartpole, learned, tracking
from qmax.config import as_plain, flatten, validate
from qmax.data import load_or_collect
from qmax.experiment import (
    EvalSettings,
    FitSettings,
    IterationResult,
    LoopState,
    NetworkSettings,
    ProbeSettings,
    RolloutSettings,
    probe_states,
    run_loop,
)
from qmax.fit import FitResult

log = logging.getLogger(__name__)

PROJECT_ROOT = Path(__file__).resolve().parents[2]
# Keys that say where results go, not what is computed: not part of the run key.
NON_IDENTITY_KEYS = ("tracking", "resume", "dataset.cache_dir")


@dataclass(frozen=True)
class JobInfo:
    """What the launcher knows about this job (filled by the entry point)."""

    name: str = "defaults"  # run name, from the overrides
    sweep_dir: str = ""  # the Hydra sweep (or run) output folder
    job_num: int = 0
    hydra_dir: Path | None = None  # the job's .hydra folder, logged as an artifact


# The modules whose code determines a run's numbers; editing one of them gives a new code
# version, so old runs are neither skipped nor resumed. (Tracking, config and analysis code
# can change without invalidating finished runs.)
NUMERICS_MODULES = (
    "cartpole", "data", "networks", "fit", "kernels", "rollout", "targets", "evaluate",
    "experiment", "learned",
)  # fmt: skip


def code_version() -> str:
    """SHA-256 (12 hex) of the numerics modules' source."""
    h = hashlib.sha256()
    pkg = Path(qmax.__file__).parent
    for name in NUMERICS_MODULES:
        path = pkg / f"{name}.py"
        if path.exists():
            h.update(name.encode() + path.read_bytes())
    return h.hexdigest()[:12]


def run_key(plain_cfg: dict) -> str:
    """Identity of a run: the resolved config minus where-it-goes keys, plus the code version."""
    flat = flatten(plain_cfg)
    ident = {
        k: v
        for k, v in flat.items()
        if not any(k == p or k.startswith(p + ".") for p in NON_IDENTITY_KEYS)
    }
    blob = json.dumps(ident, sort_keys=True, default=str) + code_version()
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True, text=True, timeout=5, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def settings(c: dict) -> dict:
    """The loop's keyword arguments, from the plain resolved config (read here, and only here)."""
    return {
        "mode": c["mode"],
        "network": NetworkSettings(
            hidden=tuple(c["network"]["hidden"]), activation=c["network"]["activation"]
        ),
        "fit_settings": FitSettings(
            lr=c["optimizer"]["lr"],
            betas=tuple(c["optimizer"]["betas"]),
            eps=c["optimizer"]["eps"],
            batch_size=c["fit"]["batch_size"],
            patience=c["fit"]["patience"],
            max_epochs=c["fit"]["max_epochs"],
            val_fraction=c["fit"]["val_fraction"],
            warm_start=c["fit"]["warm_start"],
        ),
        "rollout": RolloutSettings(horizon=c["rollout"]["horizon"], gamma=c["rollout"]["gamma"]),
        "evaluation": EvalSettings(
            episodes=c["eval"]["episodes"], steps=c["eval"]["steps"], seed=c["eval"]["seed"]
        ),
        "probe": ProbeSettings(
            points=c["eval"]["probe_points"], theta_max=c["eval"]["probe_theta_max"]
        ),
        "iterations": c["iterations"],
        "seed": c["seed"],
        "backend": c["backend"],
    }


def make_model(dynamics: dict, data, cache_dir: str, seed: int):
    """The rollout model ``M``/``R`` of ``dynamics.name``; a learned one is fitted on ``data``
    (or read from its cache in ``cache_dir``), its rollouts drawing members with ``seed``."""
    models = {
        "equations": cartpole.TrueModel,
        "learned": lambda: learned.build(
            data, dynamics, cache_dir, torch.Generator().manual_seed(seed)
        ),
    }
    return models[dynamics["name"]]()


def _state_to_dict(state: LoopState) -> dict:
    return {
        "next_iteration": state.next_iteration,
        "q_flat": state.q_flat,
        "fit": dataclasses.asdict(state.fit),
        "fit_seconds": state.fit_seconds,
        "m_data": state.m_data,
        "m_probe": state.m_probe,
        "greedy_prev": state.greedy_prev,
        "generator_state": state.generator_state,
    }


def _state_from_dict(d: dict) -> LoopState:
    return LoopState(
        next_iteration=int(d["next_iteration"]),
        q_flat=d["q_flat"],
        fit=FitResult(**d["fit"]),
        fit_seconds=float(d["fit_seconds"]),
        m_data=d["m_data"],
        m_probe=d["m_probe"],
        greedy_prev=d["greedy_prev"],
        generator_state=d["generator_state"],
    )


class _Terminated(KeyboardInterrupt):
    """SIGTERM (e.g. from a cluster scheduler), handled like Ctrl-C: the run ends as KILLED."""


def _raise_terminated(signum, frame):
    raise _Terminated(f"terminated by {signal.Signals(signum).name}")


def run(cfg: DictConfig, job: JobInfo = JobInfo()) -> str | None:
    """Run (or skip, or continue) the experiment of ``cfg``; returns the MLflow run id."""
    validate(cfg)
    plain = as_plain(cfg)
    kwargs = settings(plain)
    torch.set_num_threads(plain["threads"])

    uri = tracking.resolve_uri(plain["tracking"]["uri"], PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, plain["tracking"]["experiment"])
    key = run_key(plain)
    tags = {
        "mode": kwargs["mode"],
        "seed": str(plain["seed"]),
        "dynamics": plain["dynamics"]["name"],
        "sweep": job.sweep_dir,
        "job": str(job.job_num),
        "run_key": key,
        "code_version": code_version(),
        "git_commit": git_commit(),
    }
    found = tracking.find_run(client, experiment_id, key) if plain["resume"] == "auto" else None
    if found is not None and found[1] == tracking.FINISHED:
        log.info(
            "skip %s: run %s with the same config and code already FINISHED (resume=never reruns)",
            job.name,
            found[0],
        )
        return found[0]

    ds = plain["dataset"]
    data = load_or_collect(ds["cache_dir"], ds["size"], ds["seed"])
    model = make_model(plain["dynamics"], data, ds["cache_dir"], plain["seed"])
    is_learned = isinstance(model, learned.LearnedModel)
    model_metrics = learned.quality_metrics(model, data, model.seed) if is_learned else {}

    resume_state = None
    if found is not None:
        run_log = tracking.RunLog.reopen(
            client, found[0], {"sweep": job.sweep_dir, "job": str(job.job_num)}
        )
        saved = run_log.load_tensors(tracking.RESUME_ARTIFACT)
        resume_state = None if saved is None else _state_from_dict(saved)
        log.info(
            "resume %s: run %s (%s), continuing at iteration %d",
            job.name, found[0], found[1], 0 if resume_state is None else resume_state.next_iteration,
        )  # fmt: skip
    else:
        run_log = tracking.RunLog.create(client, experiment_id, job.name, tags, flatten(plain))
        log.info("run %s: MLflow run %s in %s", job.name, run_log.run_id, uri)

    def on_iteration(result: IterationResult, state: LoopState | None) -> None:
        i = result.iteration
        metrics = result.metrics
        if is_learned:  # model quality: once (at step 0), and the policy-value gap per iteration
            extra = learned.iteration_metrics(
                model, result.q_state, kwargs["network"], data, metrics["policy_value"],
                kwargs["rollout"], kwargs["backend"],
            )  # fmt: skip
            metrics = {**metrics, **extra, **(model_metrics if i == 0 else {})}
        run_log.log_iteration(i, metrics)
        run_log.log_tensors(result.q_state, f"checkpoints/q_iter_{i:03d}.pt")
        run_log.log_arrays(
            {"targets": result.probe_targets.float().numpy()}, f"probe/probe_iter_{i:03d}.npz"
        )
        if state is not None:
            run_log.log_tensors(_state_to_dict(state), tracking.RESUME_ARTIFACT)

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        if job.hydra_dir is not None and job.hydra_dir.is_dir():
            run_log.log_dir(job.hydra_dir, "hydra")
        if resume_state is None:
            probe = probe_states(kwargs["probe"].points, kwargs["probe"].theta_max)
            run_log.log_arrays(
                {"theta": probe[:, 2].numpy(), "actions": np.array([0, 1])}, "probe/grid.npz"
            )
        run_loop(data, model=model, on_iteration=on_iteration, resume=resume_state, **kwargs)
    except BaseException as err:
        # Ctrl-C, SIGTERM, or submitit's exit after requeueing a preempted job: KILLED; an
        # error: FAILED. Either way the next launch continues the run from its last iteration.
        interrupted = isinstance(err, KeyboardInterrupt | SystemExit)
        status = tracking.KILLED if interrupted else tracking.FAILED
        log.error(
            "%s: MLflow run %s ends %s: %s: %s",
            job.name, run_log.run_id, status, type(err).__name__, err,
        )  # fmt: skip
        run_log.end(status)
        raise
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
    run_log.end(tracking.FINISHED)
    log.info("finished %s: MLflow run %s", job.name, run_log.run_id)
    return run_log.run_id
