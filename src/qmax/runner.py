"""One experiment run from a composed config: validate, connect, skip/resume, loop, log.

This is where the config is read (once); everything below gets plain arguments. Order matters
for the standards: the config (and a user's dataset file) is checked and the tracking store
reached before any dataset collection or network work, and an MLflow run exists only once both
succeeded; from then on the run is claimed (one live run per config, :func:`claim`) and any
failure ends it FAILED (KILLED when interrupted) with the error as a tag and the log attached.
"""

from __future__ import annotations

import ast
import hashlib
import json
import logging
import signal
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

import qmax
from qmax import behaviour, envs, learned, tracking, user_data
from qmax.choices import CHECKPOINT, PROBE, PROBE_GRID, PROJECT_ROOT, RESUME_ARTIFACT
from qmax.config import QmaxConfig, as_plain, is_identity_key, params, typed
from qmax.data import Transitions, load_or_collect
from qmax.loop import IterationResult, LoopState, Settings, run_loop
from qmax.tracking import JobInfo, claim

log = logging.getLogger(__name__)


# The modules (and packages) whose code determines a run's numbers; a change of their code gives
# a new code version, so old runs are neither skipped nor resumed. (Tracking, config and analysis
# code can change without invalidating finished runs.)
NUMERICS_MODULES = (
    "envs", "data", "networks", "fit", "kernels", "rollout", "targets", "evaluate", "loop",
    "backends", "learned", "learned_kernels", "optim", "activations", "distill",
)  # fmt: skip


def _without_docstrings(tree: ast.AST) -> ast.AST:
    """``tree`` without the docstrings of its module, classes and functions (in place)."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return tree


def code_fingerprints(source: str) -> list[str]:
    """The top-level statements of a module's code, each as its syntax tree without docstrings,
    comments, formatting or positions (``ast.dump``), imports left out (they name where code
    lives, not what it computes)."""
    tree = _without_docstrings(ast.parse(source))
    return [
        ast.dump(node) for node in tree.body if not isinstance(node, ast.Import | ast.ImportFrom)
    ]


def code_version(package: Path | None = None) -> str:
    """SHA-256 (12 hex) of the numerics modules' code (every ``.py`` of a package), as syntax:
    editing a comment or a docstring, reformatting, reordering definitions or moving one between
    these modules keeps the version (finished runs stay skippable); changing what any statement
    computes gives a new one."""
    pkg = Path(qmax.__file__).parent if package is None else package
    prints = []
    for name in NUMERICS_MODULES:
        paths = sorted((pkg / name).glob("*.py")) if (pkg / name).is_dir() else [pkg / f"{name}.py"]
        for path in paths:
            if path.exists():
                prints += code_fingerprints(path.read_text())
    h = hashlib.sha256("\n".join(sorted(prints)).encode())
    return h.hexdigest()[:12]


def run_key(plain_cfg: dict, data_digest: str = "", version: str | None = None) -> str:
    """Identity of a run: the resolved config minus where-it-goes keys, plus the code version
    (``version``, else :func:`code_version`) and, for a user's dataset, the SHA-256 of its
    contents (a new file at the same path is a new run), for a controller's data
    :func:`behaviour_digest`. Unset :data:`qmax.config.ADDED_KEYS` are left out
    (:func:`qmax.config.params`), so that runs logged before those keys existed keep their key."""
    flat = params(plain_cfg)
    ident = {k: v for k, v in flat.items() if is_identity_key(k)}
    blob = (
        json.dumps(ident, sort_keys=True, default=str) + (version or code_version()) + data_digest
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def behaviour_digest(ctrl: behaviour.BehaviourController) -> str:
    """A controller's data's part of the run identity: the controller (built-in name or file
    SHA-256) and the code of :mod:`qmax.behaviour` (which is not a numerics module, so that
    adding it kept every earlier run's key; it enters only the runs whose data it makes)."""
    source = Path(behaviour.__file__).read_text()
    return behaviour.digest(ctrl, "\n".join(sorted(code_fingerprints(source))))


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


def dataset_source(
    c: QmaxConfig,
) -> tuple[Transitions | None, envs.Env, str | None, behaviour.BehaviourController | None]:
    """What a run of ``c`` learns from, checked before the store is touched (cheap): the
    environment; for a user's dataset its checked transitions and their SHA-256 (the tag
    ``dataset_sha256``); for ``dataset=controller`` the controller, checked by one call, and
    its digest (part of the run key). Collected data (``random_policy``, ``controller``) comes
    later, from the cache or a collection (:func:`collect_dataset`): None here. Returns
    ``(data, env, digest, controller)``."""
    if c.dataset.name == "random_policy":
        return None, envs.get(c.env.name), None, None
    if c.dataset.name == "controller":
        env = envs.get(c.env.name)
        ctrl = behaviour.load(c.dataset.controller, env)
        return None, env, behaviour_digest(ctrl), ctrl
    data, env = load_user_data(c)
    return data, env, user_data.digest(data), None


def collect_dataset(c: QmaxConfig, env: envs.Env, ctrl) -> Transitions:
    """The collected dataset of ``random_policy`` (``ctrl`` None) or ``controller``: from the
    cache when valid, else collected anew."""
    ds = c.dataset
    if ctrl is None:
        return load_or_collect(env, ds.cache_dir, ds.size, ds.seed)
    return behaviour.load_or_collect(
        env, ctrl, ds.cache_dir, ds.size, ds.seed, ds.epsilon, ds.random_part
    )


def load_dataset(c: QmaxConfig) -> tuple[Transitions, envs.Env, str | None]:
    """The transitions a run of ``c`` trains on, as :func:`run` obtains them
    (:func:`dataset_source`, then the cache or a collection), its environment and the user data's
    SHA-256 (the run's tag ``dataset_sha256``; None for collected data)."""
    data, env, digest, ctrl = dataset_source(c)
    if data is None:
        data = collect_dataset(c, env, ctrl)
    return data, env, (digest if ctrl is None else None)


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


class _Terminated(KeyboardInterrupt):
    """SIGTERM (e.g. from a cluster scheduler), handled like Ctrl-C: the run ends as KILLED."""


def _raise_terminated(signum, frame):
    # a second signal while the run ends (a scheduler may repeat it) is noted, not raised: the
    # end (status KILLED, the error tag, the log, the released lease) is not cut short
    signal.signal(signum, _note_repeated)
    err = _Terminated(f"terminated by {signal.Signals(signum).name}")
    if not tracking.defer(err):  # inside a store call: raised when the call returns
        raise err


def interruption(err: BaseException) -> BaseException | None:
    """The interruption (Ctrl-C, SIGTERM's :class:`_Terminated`, ``SystemExit``) behind ``err``:
    ``err`` itself, or one in its chain of causes. A signal handler that raises while compiled
    code returns (numba's dispatcher boxing a result) leaves its exception set under a result,
    which Python reports as ``SystemError: ... returned a result with an exception set`` with
    the interruption as its cause; that run was interrupted, not failed."""
    seen: set[int] = set()
    current: BaseException | None = err
    while current is not None and id(current) not in seen:
        if isinstance(current, KeyboardInterrupt | SystemExit):
            return current
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return None


def _note_repeated(signum, frame):
    log.warning("%s again: the run is already ending", signal.Signals(signum).name)


def run(cfg: DictConfig, job: JobInfo = JobInfo()) -> str | None:  # noqa: B008 (frozen)
    """Run (or skip, or continue) the experiment of ``cfg``; returns the MLflow run id."""
    c = typed(cfg)  # validated: every range checked before any work
    plain = as_plain(cfg)
    torch.set_num_threads(c.threads)
    data, env, digest, ctrl = dataset_source(c)  # a user's data or a controller: checked

    uri = tracking.resolve_uri(c.tracking.uri, PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, c.tracking.experiment)
    version = code_version()  # parses the numerics modules: once per run
    key = run_key(plain, digest or "", version)
    tags = {
        "mode": str(c.mode),
        "seed": str(c.seed),
        "env": env.name,
        "state_dim": str(env.state_dim),
        "n_actions": str(env.n_actions),
        "dataset": str(c.dataset.name),
        **({"dataset_sha256": digest} if digest and ctrl is None else {}),
        **(_controller_tags(c.dataset, ctrl) if ctrl is not None else {}),
        "dynamics": c.dynamics.name,
        "sweep": job.sweep_dir,
        "job": str(job.job_num),
        "host": socket.gethostname(),  # the node the run (its latest launch) ran on
        "run_key": key,
        "code_version": version,
        "git_commit": git_commit(),
        **({"variant": c.variant} if c.variant else {}),
    }
    claimed = claim(
        client, experiment_id, uri, key, c.resume, job, tags, params(plain),
        settle_s=c.tracking.claim_settle_s,
    )  # fmt: skip
    if claimed.skipped:
        log.info("%s: %s", job.name, tracking.ui_url(uri, experiment_id, claimed.run_log.run_id))
        return claimed.run_log.run_id
    run_log, found_status = claimed.run_log, claimed.resumed_from

    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    heartbeat = tracking.Heartbeat(uri, run_log.run_id, run_log.token)
    try:
        _run_claimed(c, env, data, ctrl, job, run_log, found_status, heartbeat, uri)
    finally:  # the handler stays until the run has ended (a SIGTERM before that ends it KILLED)
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)
    log.info(
        "finished %s: MLflow run %s, %s",
        job.name, run_log.run_id, tracking.ui_url(uri, experiment_id, run_log.run_id),
    )  # fmt: skip
    return run_log.run_id


def _controller_tags(ds, ctrl: behaviour.BehaviourController) -> dict[str, str]:
    """What a controller's data were made with (the measured behaviour follows, :func:`_collect`)."""
    return {
        "dataset_controller": ctrl.spec,
        **({} if ctrl.builtin else {"dataset_controller_sha256": ctrl.ident}),
        "dataset_epsilon": f"{ds.epsilon:g}",
        "dataset_random_part": f"{ds.random_part:g}",
    }


def _collect(c, env, ctrl, run_log) -> Transitions:
    """The collected dataset of ``random_policy`` or ``controller`` (cached), its behaviour
    logged as the run's tags ``dataset_<statistic>`` (:func:`qmax.behaviour.statistics`)."""
    data = collect_dataset(c, env, ctrl)
    made = {"dataset_controller": "random", "dataset_epsilon": "1"} if ctrl is None else {}
    stats = behaviour.statistics(data, env)
    run_log.set_tags({**made, **{f"dataset_{k}": f"{v:.6g}" for k, v in stats.items()}})
    log.info(
        "dataset: %d complete episodes, mean length %.1f (min %d, max %d), mean return %.2f, "
        "%d terminal transitions", stats["episodes"], stats["mean_episode_length"],
        stats["min_episode_length"], stats["max_episode_length"], stats["mean_return"],
        stats["terminal_transitions"],
    )  # fmt: skip
    return data


def _run_claimed(c, env, data, ctrl, job, run_log, found_status, heartbeat, uri) -> None:
    """The claimed run from its data to its end: FINISHED, or KILLED/FAILED on any exception
    (the log attached, the lease released)."""
    with heartbeat:
        try:
            ds = c.dataset
            if data is None:
                data = _collect(c, env, ctrl, run_log)
            model = make_model(c, env, data, ds.cache_dir)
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
            _train(c, env, data, model, run_log, job, resume_state)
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
        values = env.probe.states(c.eval.probe_points)[:, env.probe.variable]
        run_log.log_arrays({"values": values.numpy(), **probe_grid(env)}, PROBE_GRID)
    run_loop(
        data, Settings.of(c), env=env, model=model, on_iteration=on_iteration, resume=resume_state
    )
