"""One experiment run from a composed config: validate, connect, skip/resume, loop, log.

This is where the config is read (once); everything below gets plain arguments. Order matters
for the standards: the config (and a user's dataset file) is checked and the tracking store
reached before any dataset collection or network work, and an MLflow run exists only once both
succeeded; from then on the run is claimed (one live run per config, :func:`claim`) and any
failure ends it FAILED (KILLED when interrupted) with the error as a tag and the log attached.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

import qmax
from qmax import envs, learned, tracking, user_data
from qmax.config import QmaxConfig, as_plain, flatten, is_identity_key, typed
from qmax.data import Transitions, load_or_collect
from qmax.experiment import IterationResult, LoopState, run_loop
from qmax.fit import FitResult

log = logging.getLogger(__name__)

PROJECT_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class JobInfo:
    """What the launcher knows about this job (filled by the entry point)."""

    name: str = "defaults"  # run name, from the overrides
    sweep_dir: str = ""  # the Hydra sweep (or run) output folder
    job_num: int = 0
    hydra_dir: Path | None = None  # the job's .hydra folder, logged as an artifact
    log_file: Path | None = None  # the job's log file, logged as the artifact logs/ at the end


# The modules (and packages) whose code determines a run's numbers; editing one of them gives a
# new code version, so old runs are neither skipped nor resumed. (Tracking, config and analysis
# code can change without invalidating finished runs.)
NUMERICS_MODULES = (
    "envs", "data", "networks", "fit", "kernels", "rollout", "targets", "evaluate",
    "experiment", "learned",
)  # fmt: skip


def code_version() -> str:
    """SHA-256 (12 hex) of the numerics modules' source (every ``.py`` of a package)."""
    h = hashlib.sha256()
    pkg = Path(qmax.__file__).parent
    for name in NUMERICS_MODULES:
        paths = sorted((pkg / name).glob("*.py")) if (pkg / name).is_dir() else [pkg / f"{name}.py"]
        for path in paths:
            if path.exists():
                h.update(str(path.relative_to(pkg)).encode() + path.read_bytes())
    return h.hexdigest()[:12]


def run_key(plain_cfg: dict, data_digest: str = "") -> str:
    """Identity of a run: the resolved config minus where-it-goes keys, plus the code version
    (and, for a user's dataset, the SHA-256 of its contents: a new file at the same path is a
    new run)."""
    flat = flatten(plain_cfg)
    ident = {k: v for k, v in flat.items() if is_identity_key(k)}
    blob = json.dumps(ident, sort_keys=True, default=str) + code_version() + data_digest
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


def _uses_reward_formula(cfg: QmaxConfig) -> bool:
    return cfg.dynamics.name == "equations" or cfg.dynamics.reward == "known"


def load_user_data(cfg: QmaxConfig) -> tuple[Transitions, envs.Env]:
    """``dataset=file`` / ``dataset=minari``: the checked transitions, and the environment: the
    named one (the data's states must be its states, and where the rollouts use its reward
    formula, the logged rewards must be that formula's), or, for ``env=none``, one made from the
    data (:func:`qmax.envs.from_data`). Raises :class:`qmax.user_data.DatasetError`."""
    ds = cfg.dataset
    named = None if cfg.env.name == envs.NONE else envs.get(cfg.env.name)
    n_actions = named.n_actions if named is not None else ds.n_actions
    min_rows = max(cfg.fit.batch_size, 10)
    kwargs = {"n_actions": n_actions, "min_rows": min_rows, "limit": ds.size}
    if ds.name == "file":
        data = user_data.load_file(ds.path, **kwargs)
        where = f"dataset.path={ds.path!r}"
    else:
        data = user_data.load_minari(ds.id, **kwargs)
        where = f"dataset.id={ds.id!r}"
    if named is None:
        return data, envs.from_data(data.s_t, n_actions or int(data.a_t.max()) + 1)
    if data.s_t.shape[1] != named.state_dim:
        raise user_data.DatasetError(
            f"{where}: array s_t has {data.s_t.shape[1]} state variables, env={named.name} has "
            f"{named.state_dim} ({', '.join(named.state_names)}); use env=none for other data"
        )
    if _uses_reward_formula(cfg):
        formula = named.reward(data.s_t, data.a_t, data.s_tp1)
        gap = float((formula - data.r_t).abs().max())
        if gap > 1e-6 * max(1.0, float(formula.abs().max())):
            raise user_data.DatasetError(
                f"{where}: array r_t is not env={named.name}'s reward formula "
                f"({named.reward_definition}; largest difference {gap:.3g}), which the rollouts "
                "would use: use dynamics=learned dynamics.reward=learned, or save that reward"
            )
    return data, named


def make_model(cfg: QmaxConfig, env: envs.Env, data, cache_dir: str):
    """The rollout model ``M``/``R`` of ``cfg.dynamics.name``: ``env``'s equations, or a learned
    model fitted on ``data`` (or read from its cache in ``cache_dir``), whose rollouts draw
    members with the run seed."""
    models = {
        "equations": lambda: envs.EquationsModel(env),
        "learned": lambda: learned.build(
            data, cfg.dynamics, cache_dir, torch.Generator().manual_seed(cfg.seed), env
        ),
    }
    return models[cfg.dynamics.name]()


def probe_grid(env: envs.Env) -> dict[str, np.ndarray]:
    """What ``probe/grid.npz`` holds besides the swept values: the variable and the actions."""
    return {
        "variable": np.array(env.state_names[env.probe.variable]),
        "label": np.array(env.probe.label),
        "actions": np.arange(env.n_actions),
        "action_names": np.array(env.action_names),
    }


def _state_to_dict(state: LoopState) -> dict:
    """The resume state as plain tensors and numbers (``torch.load(weights_only=True)`` reads it)."""
    d = {f.name: getattr(state, f.name) for f in dataclasses.fields(LoopState)}
    d["fit"] = dataclasses.asdict(state.fit)
    return d


def _state_from_dict(d: dict) -> LoopState:
    """The inverse of :func:`_state_to_dict`; fields an older state lacks take their defaults."""
    known = {f.name for f in dataclasses.fields(LoopState)}
    kwargs = {k: v for k, v in d.items() if k in known}
    kwargs["fit"] = FitResult(**kwargs["fit"])
    kwargs["next_iteration"] = int(kwargs["next_iteration"])
    kwargs["fit_seconds"] = float(kwargs["fit_seconds"])
    return LoopState(**kwargs)


class _Terminated(KeyboardInterrupt):
    """SIGTERM (e.g. from a cluster scheduler), handled like Ctrl-C: the run ends as KILLED."""


def _raise_terminated(signum, frame):
    raise _Terminated(f"terminated by {signal.Signals(signum).name}")


def run(cfg: DictConfig, job: JobInfo = JobInfo()) -> str | None:
    """Run (or skip, or continue) the experiment of ``cfg``; returns the MLflow run id."""
    c = typed(cfg)  # validated: every range checked before any work
    plain = as_plain(cfg)
    torch.set_num_threads(c.threads)
    data = digest = None
    if c.dataset.name == "random_policy":
        env = envs.get(c.env.name)
    else:  # a user's dataset: read and checked before the store is touched (cheap)
        data, env = load_user_data(c)
        digest = user_data.digest(data)

    uri = tracking.resolve_uri(c.tracking.uri, PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, c.tracking.experiment)
    key = run_key(plain, digest or "")
    tags = {
        "mode": str(c.mode),
        "seed": str(c.seed),
        "env": env.name,
        "state_dim": str(env.state_dim),
        "n_actions": str(env.n_actions),
        "dataset": str(c.dataset.name),
        **({"dataset_sha256": digest} if digest else {}),
        "dynamics": c.dynamics.name,
        "sweep": job.sweep_dir,
        "job": str(job.job_num),
        "run_key": key,
        "code_version": code_version(),
        "git_commit": git_commit(),
        **({"variant": c.variant} if c.variant else {}),
    }
    claimed = claim(client, experiment_id, uri, key, c.resume, job, tags, flatten(plain))
    if claimed.skipped:
        return claimed.run_log.run_id
    run_log, found_status = claimed.run_log, claimed.resumed_from

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    with tracking.Heartbeat(uri, run_log.run_id):
        try:
            ds = c.dataset
            if data is None:
                data = load_or_collect(env, ds.cache_dir, ds.size, ds.seed)
            model = make_model(c, env, data, ds.cache_dir)
            is_learned = isinstance(model, learned.LearnedModel)
            model_metrics = learned.quality_metrics(model, data, model.seed) if is_learned else {}
            resume_state = None
            if found_status is not None:
                saved = run_log.load_tensors(tracking.RESUME_ARTIFACT)
                resume_state = None if saved is None else _state_from_dict(saved)
                log.info(
                    "resume %s: run %s (%s), continuing at iteration %d",
                    job.name, run_log.run_id, found_status,
                    0 if resume_state is None else resume_state.next_iteration,
                )  # fmt: skip
            else:
                log.info("run %s: MLflow run %s in %s", job.name, run_log.run_id, uri)
            _train(c, env, data, model, model_metrics, run_log, job, resume_state)
        except BaseException as err:
            _end_failed(run_log, job, err)
            raise
        finally:
            if in_main_thread:
                signal.signal(signal.SIGTERM, previous)
        _attach_log(run_log, job)
        run_log.end(tracking.FINISHED)
    log.info("finished %s: MLflow run %s", job.name, run_log.run_id)
    return run_log.run_id


@dataclass(frozen=True)
class Claim:
    """What :func:`claim` decided: a FINISHED run to skip, or the run this launch now holds
    (``resumed_from``: the status it continues from, None for a new run)."""

    run_log: tracking.RunLog
    skipped: bool = False
    resumed_from: str | None = None


def claim(
    client, experiment_id: str, uri: str, key: str, resume: str, job: JobInfo, tags: dict,
    params: dict, poll_s: float = 5.0,
) -> Claim:  # fmt: skip
    """Find the config's run and claim it (under the SQLite store's file lock, so that two
    launches cannot both claim one config):

    * FINISHED (``resume=auto|wait``): skip it; it joins this sweep (tag :func:`also_sweep_tag`);
    * RUNNING under a fresh lease (another launch is working on it): :class:`LiveRunError`
      naming the run and the holder, or with ``resume=wait`` wait until the lease ends;
    * RUNNING with a stale lease, KILLED or FAILED: continue it (:meth:`RunLog.reopen`);
    * none (or ``resume=never``): a new run. Either way the lease is this process's.
    """
    while True:
        with tracking.store_lock(uri):
            run = tracking.find_run(client, experiment_id, key) if resume != "never" else None
            if run is None:
                run_log = tracking.RunLog.create(
                    client, experiment_id, job.name,
                    {**tags, tracking.LEASE_TAG: tracking.lease_value()}, params,
                )  # fmt: skip
                return Claim(run_log)
            rid, status = run.info.run_id, run.info.status
            if status == tracking.FINISHED:
                log.info(
                    "skip %s: run %s with the same config and code already FINISHED "
                    "(resume=never reruns)", job.name, rid,
                )  # fmt: skip
                if job.sweep_dir and run.data.tags.get("sweep") != job.sweep_dir:
                    tracking.RunLog(client, rid).set_tags(
                        {tracking.also_sweep_tag(job.sweep_dir): job.sweep_dir}
                    )
                return Claim(tracking.RunLog(client, rid), skipped=True)
            lease = run.data.tags.get(tracking.LEASE_TAG)
            now = time.time()
            if status != tracking.RUNNING or not tracking.lease_is_fresh(lease, now):
                run_log = tracking.RunLog.reopen(
                    client, rid,
                    {"sweep": job.sweep_dir, "job": str(job.job_num),
                     tracking.LEASE_TAG: tracking.lease_value()},
                )  # fmt: skip
                return Claim(run_log, resumed_from=status)
            holder = tracking.describe_lease(lease, now)
        if resume != "wait":
            raise tracking.LiveRunError(
                f"{job.name}: run {rid} of this config is RUNNING, held by {holder}: not "
                "touched (relaunch with resume=wait to wait for it, or resume=never for a "
                "separate run)"
            )
        log.info("wait %s: run %s is RUNNING, held by %s", job.name, rid, holder)
        time.sleep(poll_s)


def _attach_log(run_log: tracking.RunLog, job: JobInfo) -> None:
    """The job's log file as the artifact ``logs/`` (best effort: a missing file is skipped)."""
    if job.log_file is not None and job.log_file.is_file():
        try:
            run_log.log_file(job.log_file, "logs")
        except Exception as err:  # never hide the run's own outcome behind its log
            log.warning("run %s: log not attached (%s)", run_log.run_id, err)


def _end_failed(run_log: tracking.RunLog, job: JobInfo, err: BaseException) -> None:
    """End the run KILLED (Ctrl-C, SIGTERM, submitit's exit after a requeue) or FAILED (an
    error), with the error as the tag ``error`` and the log attached; the next launch continues
    it from its last iteration."""
    interrupted = isinstance(err, KeyboardInterrupt | SystemExit)
    status = tracking.KILLED if interrupted else tracking.FAILED
    log.error(
        "%s: MLflow run %s ends %s: %s: %s",
        job.name, run_log.run_id, status, type(err).__name__, err,
    )  # fmt: skip
    try:
        run_log.set_tags({"error": f"{type(err).__name__}: {err}"[:4000]})
        _attach_log(run_log, job)
    finally:
        run_log.end(status)


def _train(c, env, data, model, model_metrics, run_log, job, resume_state) -> None:
    """The loop of one claimed run, logging every iteration to ``run_log``."""
    is_learned = isinstance(model, learned.LearnedModel)

    def on_iteration(result: IterationResult, state: LoopState | None) -> None:
        i = result.iteration
        metrics = result.metrics
        if is_learned:  # model quality: once (at step 0), and the policy-value gap per iteration
            extra = learned.iteration_metrics(
                model, result.q_state, c.network, data, metrics["policy_value"], c.rollout,
                c.backend,
            )  # fmt: skip
            metrics = {**metrics, **extra, **(model_metrics if i == 0 else {})}
        run_log.log_iteration(i, metrics)
        run_log.log_tensors(result.q_state, f"checkpoints/q_iter_{i:03d}.pt")
        if result.probe_targets is not None:
            run_log.log_arrays(
                {"targets": result.probe_targets.float().numpy()}, f"probe/probe_iter_{i:03d}.npz"
            )
        if state is not None:
            run_log.log_tensors(_state_to_dict(state), tracking.RESUME_ARTIFACT)

    if job.hydra_dir is not None and job.hydra_dir.is_dir():
        run_log.log_dir(job.hydra_dir, "hydra")
    if resume_state is None:
        values = env.probe.states(c.eval.probe_points)[:, env.probe.variable]
        run_log.log_arrays({"values": values.numpy(), **probe_grid(env)}, "probe/grid.npz")
    run_loop(data, c, env=env, model=model, on_iteration=on_iteration, resume=resume_state)
