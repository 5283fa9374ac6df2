"""One experiment run from a composed config: claim, build, loop, log.

This is where the config is read (once); everything below gets plain arguments. Order matters
for the standards: the config (and a user's dataset file) is checked and the tracking store
reached before any dataset collection or network work, and an MLflow run exists only once both
succeeded; from then on the run is claimed (one live run per config, :func:`claim`) and any
failure ends it FAILED (KILLED when interrupted) with the error as a tag and the log attached.
What decides numbers lives in the hashed rooms: the dataset sources (:mod:`qmax.data.sources`),
the rollout models (:mod:`qmax.models.builders`) and the loop (:mod:`qmax.loop`).
"""

from __future__ import annotations

import logging

import torch
from omegaconf import DictConfig

from qmax.choices import CHECKPOINT, PROBE, PROBE_GRID, PROJECT_ROOT, RESUME_ARTIFACT
from qmax.data import sources, user_data
from qmax.experiment import summary, tracking
from qmax.experiment.config import QmaxConfig, as_plain, params, typed
from qmax.experiment.identity import code_version, identity_tags, run_key
from qmax.experiment.signals import interruption, sigterm_as_interrupt
from qmax.experiment.tracking import JobInfo, claim
from qmax.loop import IterationResult, LoopState, Settings, run_loop
from qmax.models import builders

log = logging.getLogger(__name__)


def run_tags(c: QmaxConfig, job: JobInfo, prep: sources.Prepared, key: str, version: str) -> dict:
    """The tags of a run of ``c``: what it is (mode, seed, dynamics, variant), where it ran
    (sweep, job) and :func:`qmax.experiment.identity.identity_tags`."""
    return {
        "mode": str(c.mode),
        "seed": str(c.seed),
        **identity_tags(prep.env, str(c.dataset.name), prep.tags, key, version),
        "dynamics": c.dynamics.name,
        "sweep": job.sweep_dir,
        "job": str(job.job_num),
        **({"variant": c.variant} if c.variant else {}),
        **dict(job.tags),
    }


def run(cfg: DictConfig, job: JobInfo = JobInfo()) -> str | None:  # noqa: B008 (frozen)
    """Run (or skip, or continue) the experiment of ``cfg``; returns the MLflow run id."""
    c = typed(cfg)  # validated: every range checked before any work
    plain = as_plain(cfg)
    torch.set_num_threads(c.threads)
    prep = sources.prepare(sources.Request.of(c))  # a user's data or a controller: checked

    uri = tracking.resolve_uri(c.tracking.uri, PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, c.tracking.experiment)
    version = code_version()  # parses the hashed rooms: once per run
    key = run_key(plain, prep.digest, version)
    claimed = claim(
        client, experiment_id, uri, key, c.resume, job, run_tags(c, job, prep, key, version),
        params(plain), settle_s=c.tracking.claim_settle_s,
    )  # fmt: skip
    if claimed.skipped:
        log.info("%s: %s", job.name, tracking.ui_url(uri, experiment_id, claimed.run_log.run_id))
        return claimed.run_log.run_id
    run_log = claimed.run_log
    heartbeat = tracking.Heartbeat(uri, run_log.run_id, run_log.token)
    ui = tracking.ui_url(uri, experiment_id, run_log.run_id)
    with sigterm_as_interrupt():  # until the run has ended: a SIGTERM before that ends it KILLED
        found = _run_claimed(c, prep, job, run_log, claimed.resumed_from, heartbeat, uri, ui)
    # the run's last line says what it found: the selection, not the last iteration
    log.info("finished %s: %sMLflow run %s, %s", job.name, f"{found}; " if found else "",
             run_log.run_id, ui)  # fmt: skip
    return run_log.run_id


def _run_claimed(c, prep, job, run_log, found_status, heartbeat, uri, ui) -> str | None:
    """The claimed run from its data to its end: FINISHED, or KILLED/FAILED on any exception
    (the log attached, the lease released). Returns its selection summary (None: none)."""
    with heartbeat:
        try:
            data = prep.load()
            if prep.collected:
                run_log.set_tags(sources.collected_tags(prep, data))
            if found_status is None:
                _log_dataset(run_log, c, prep, data)
            model = builders.build(c.dynamics, prep.env, data, c.dataset.cache_dir, c.seed)
            resume_state = None
            if found_status is not None:
                saved = run_log.load_tensors(RESUME_ARTIFACT)
                resume_state = None if saved is None else LoopState.from_dict(saved)
                log.info(
                    "resume %s: run %s (%s), continuing at iteration %d",
                    job.name, run_log.run_id, found_status,
                    0 if resume_state is None else resume_state.next_iteration,
                )  # fmt: skip
            else:
                log.info("run %s: MLflow run %s in %s", job.name, run_log.run_id, uri)
            _train(c, prep.env, data, model, run_log, job, resume_state)
            found = _summarise(run_log, ui)
            _attach_log(run_log, job)
        except BaseException as err:
            heartbeat.stop()  # no beat renews the lease that the end releases
            cause = interruption(err)
            _end_failed(run_log, job, err if cause is None else cause)
            if cause is not None and cause is not err:
                # an interruption that surfaced as another error still stops the sweep (a
                # launcher runs on past a plain Exception, not past a KeyboardInterrupt)
                raise cause from None
            raise
        heartbeat.stop()
        run_log.end(tracking.FINISHED)
        return found


def _summarise(run_log, ui: str) -> str | None:
    """The run's selection summary, also set as its MLflow description (best effort: a store
    hiccup here never fails a finished loop)."""
    try:
        return summary.describe(run_log, ui)
    except Exception as err:
        log.warning("run %s: no summary (%s)", run_log.run_id, err)
        return None


def _log_dataset(run_log, c: QmaxConfig, prep: sources.Prepared, data) -> None:
    """The transitions as the run's MLflow dataset input (best effort: never fails the run)."""
    arrays = {k: getattr(data, k).numpy() for k in ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")}
    name = f"{prep.env.name} {c.dataset.name} ({len(data)} transitions)"
    try:
        run_log.log_dataset(name, user_data.digest(data)[:16], prep.source, arrays)
    except Exception as err:
        log.warning("run %s: dataset input not logged (%s)", run_log.run_id, err)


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
    resume = f"; resume it with: {job.command}" if interrupted and job.command else ""
    log.error(
        "%s: MLflow run %s ends %s: %s: %s%s",
        job.name, run_log.run_id, status, type(err).__name__, err, resume,
    )  # fmt: skip
    if interrupted:  # the entry point says nothing more (the line above is the run's last)
        err.qmax_ended = run_log.run_id
    try:
        run_log.set_tags({"error": f"{type(err).__name__}: {err}"[:4000]})
        _attach_log(run_log, job)
    finally:
        run_log.end(status)


def _train(c, env, data, model, run_log, job, resume_state) -> None:
    """The loop of one claimed run, logging every iteration to ``run_log``."""
    quality = model.quality_metrics(data)  # a learned model's errors, logged at step 0

    def on_iteration(result: IterationResult, state: LoopState | None) -> None:
        i = result.iteration
        metrics = {**result.metrics, **(quality if i == 0 else {})}
        run_log.log_iteration(i, metrics)
        run_log.log_tensors(result.q_state, CHECKPOINT.format(i))
        if result.probe_targets is not None:
            run_log.log_arrays({"targets": result.probe_targets.float().numpy()}, PROBE.format(i))
        if state is not None:
            run_log.log_tensors(state.to_dict(), RESUME_ARTIFACT)

    if job.hydra_dir is not None and job.hydra_dir.is_dir():
        run_log.log_dir(job.hydra_dir, "hydra")
    if resume_state is None:
        run_log.log_arrays(env.probe_grid(c.eval.probe_points), PROBE_GRID)
    run_loop(
        data, Settings.of(c), env=env, model=model, on_iteration=on_iteration, resume=resume_state
    )
