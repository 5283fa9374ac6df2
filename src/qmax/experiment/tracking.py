"""MLflow tracking: the only module on the training path that talks to MLflow.

One experiment run is one MLflow run. The store is an embedded SQLite file in the project by
default (artifacts beside it); ``tracking.uri`` or ``MLFLOW_TRACKING_URI`` points elsewhere, e.g.
at an MLflow server. Writes to SQLite are retried when another job holds the database lock, and
the database and experiment are created under a file lock, so that parallel jobs do not race.

One live run per config: a run holds a *lease*, the tag ``lease`` = ``{"host", "pid", "time"}``
(JSON), written when the run is claimed and renewed by a :class:`Heartbeat` thread every
:data:`LEASE_RENEW_S` seconds (not with every iteration's metrics: in MLflow's SQL store a tag
costs a fifth of a metrics batch, and iterations come faster than that). A RUNNING run's lease
is fresh (:func:`lease_is_fresh`) while it is younger than :data:`LEASE_TTL_S` and, on this
host, its process is alive; a launch of the same config leaves a run with a fresh lease alone. A stale
lease (SIGKILL, a lost node) is taken over; a run that ends releases its lease. With a SQLite
store, finding and claiming a run happen under the store's file lock, so two launches of one
config cannot both claim it. A server has no such lock: there a claim is written first and
decided after :data:`CLAIM_SETTLE_S` seconds (a tie-break every launch of the key computes
alike, see :func:`claim`), and the launches that lose withdraw and exit with
:class:`LiveRunError`.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import random
import socket
import tempfile
import threading
import time
import urllib.parse
import uuid
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from mlflow.entities import Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

log = logging.getLogger(__name__)

T = TypeVar("T")
FINISHED, RUNNING, FAILED, KILLED = "FINISHED", "RUNNING", "FAILED", "KILLED"
LEASE_TAG = "lease"
LEASE_RENEW_S = 15.0  # the heartbeat renews a run's lease this often
LEASE_TTL_S = 120.0  # a lease not renewed for this long is stale (its holder is gone)
CLAIM_SETTLE_S = 3.0  # on a server: a claim is decided this long after it was written
LOST_TAG = "claim_lost_to"  # tag of a run withdrawn by a launch that lost the tie-break
ALSO_SWEEP_PREFIX = "also_sweep_"  # tag of a run that a later sweep skipped (it is part of it)
SQLITE_MAGIC = b"SQLite format 3\x00"


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message names the URI and the cause."""


class LiveRunError(RuntimeError):
    """The config's run is RUNNING under a fresh lease held by another launch: not touched."""


# -- leases ----------------------------------------------------------------------------------
def new_token() -> str:
    """The mark of one claim (a lease carries it, so that a claim recognises its own lease)."""
    return uuid.uuid4().hex[:16]


def lease_value(now: float | None = None, token: str = "", released: bool = False) -> str:
    """This process's lease: ``{"host", "pid", "time"}`` as JSON, with the claim's ``token``
    and, once the run has ended, ``released``."""
    t = time.time() if now is None else now
    lease = {"host": socket.gethostname(), "pid": os.getpid(), "time": round(t, 3)}
    if token:
        lease["token"] = token
    if released:
        lease["released"] = True
    return json.dumps(lease)


def lease_token(value: str | None) -> str:
    """The claim token of a lease tag ('' when it has none or cannot be read)."""
    try:
        return str(json.loads(value).get("token", "")) if value else ""
    except (ValueError, TypeError, AttributeError):
        return ""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def lease_is_fresh(value: str | None, now: float, ttl: float = LEASE_TTL_S) -> bool:
    """Whether a lease tag still holds: renewed less than ``ttl`` seconds ago and, when its holder
    is on this host, that process is alive. No lease (a run from before leases), an unreadable
    one, or one released when its run ended, is stale."""
    try:
        lease = json.loads(value) if value else None
        host, pid, t = lease["host"], int(lease["pid"]), float(lease["time"])
    except (ValueError, TypeError, KeyError):
        return False
    if lease.get("released") or now - t >= ttl:
        return False
    return _pid_alive(pid) if host == socket.gethostname() else True


def describe_lease(value: str | None, now: float) -> str:
    """``host pid N, renewed S s ago`` for messages."""
    try:
        lease = json.loads(value)
        return f"host {lease['host']} pid {lease['pid']}, renewed {now - float(lease['time']):.0f} s ago"
    except (ValueError, TypeError, KeyError):
        return "an unknown holder"


class Heartbeat:
    """A daemon thread renewing ``run_id``'s lease (of claim ``token``) every ``interval``
    seconds until :meth:`stop` (its own client: MLflow clients are not shared across threads
    here). Stop it before the run ends, so that no beat renews a released lease."""

    def __init__(self, uri: str, run_id: str, token: str = "", interval: float | None = None):
        self.client = MlflowClient(tracking_uri=uri)
        self.run_id, self.token = run_id, token
        self.interval = LEASE_RENEW_S if interval is None else interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"lease-{run_id[:8]}", daemon=True)

    def _beat(self) -> None:
        while not self._stop.wait(self.interval):
            try:
                _retry(self.client.set_tag, self.run_id, LEASE_TAG, lease_value(token=self.token))
            except Exception as err:  # a missed beat is not fatal: the next one may succeed
                log.warning("run %s: lease not renewed (%s)", self.run_id, err)

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def stop(self) -> None:
        """No beat after this returns (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=30)

    def __exit__(self, *exc) -> None:
        self.stop()


def also_sweep_tag(sweep: str) -> str:
    """The tag key that marks a run as part of ``sweep`` besides the one it was made in."""
    return ALSO_SWEEP_PREFIX + hashlib.sha256(sweep.encode()).hexdigest()[:12]


def default_uri(project_root: Path) -> str:
    return f"sqlite:///{(project_root / 'mlflow.db').resolve()}"


def resolve_uri(uri: str | None, project_root: Path) -> str:
    """Config value, else ``$MLFLOW_TRACKING_URI``, else the embedded SQLite store."""
    return uri or os.environ.get("MLFLOW_TRACKING_URI") or default_uri(project_root)


UI_ADDRESS = "http://127.0.0.1:5000"  # where `make ui` serves the embedded store


def ui_url(uri: str, experiment_id: str | None, run_id: str | None = None) -> str:
    """The MLflow UI page of an experiment's runs (of one run; of the experiments list without an
    experiment): the server's own address for an ``http(s)`` store, else :data:`UI_ADDRESS`
    (``make ui``). MLflow 3 opens on its GenAI onboarding unless the page asks for the
    machine-learning view (``workflowType``)."""
    base = uri.rstrip("/") if uri.startswith(("http://", "https://")) else UI_ADDRESS
    page = f"{base}/#/experiments"
    if experiment_id is not None:
        page += f"/{experiment_id}"
        if run_id is not None:
            page += f"/runs/{run_id}"
    return page + "?workflowType=machine_learning"


# -- termination deferred while the main thread is inside a store call --------------------------
# A signal handler that raises (the runner's SIGTERM) can interrupt MLflow's SQLAlchemy session
# half-way through its commit or its clean-up; its connection then keeps the SQLite write lock for
# the life of the process, and every later write, the run's own end included, waits on it. So
# while the main thread is inside a store call, the handler hands its exception to :func:`defer`,
# and it is raised as soon as the call returns.
_store_depth = 0  # the main thread's nesting of store calls
_deferred: list[BaseException] = []


@contextlib.contextmanager
def _store_call() -> Iterator[None]:
    global _store_depth
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _store_depth += 1
    try:
        yield
    finally:
        _store_depth -= 1
        if _store_depth == 0 and _deferred:
            raise _deferred.pop()


def defer(err: BaseException) -> bool:
    """For a signal handler: keep ``err`` to raise when the main thread's store call returns
    (True), or False when the main thread is not inside one (raise it now)."""
    if _store_depth > 0:
        _deferred[:] = [err]
        return True
    return False


def _retry(fn: Callable[..., T], *args: Any, attempts: int = 30, **kwargs: Any) -> T:
    """Call ``fn`` (a store call: a termination signal waits for it), retrying while SQLite
    reports that another process holds the lock."""
    for attempt in range(attempts):
        try:
            with _store_call():
                return fn(*args, **kwargs)
        except Exception as err:  # sqlalchemy's OperationalError arrives wrapped in MlflowException
            if "database is locked" not in str(err) or attempt == attempts - 1:
                raise
            time.sleep(0.05 * (attempt + 1) + random.random() * 0.1)
    raise AssertionError("unreachable")


@contextlib.contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """An exclusive file lock beside a SQLite store (no-op for other stores)."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    db = Path(uri.removeprefix("sqlite:///"))
    if not db.parent.is_dir():
        raise TrackingError(f"cannot use tracking store {uri!r}: folder {db.parent} does not exist")
    with open(db.with_name(db.name + ".lock"), "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


# Checking a server: each request's limit, and how many times a request that timed out (a
# server that is up but busy: it accepted the connection) is tried before the check fails. A
# server that refuses the connection or an unknown host fails at once.
CHECK_TIMEOUT_S = 10
CHECK_ATTEMPTS = 6

# How long a server's "permission denied" (HTTP 403) on an experiment is asked about again before
# it counts: MLflow's basic-auth app grants an experiment's creator its permission after the
# request that created the experiment, so another job of the same user (a sweep's jobs start
# together and race to create it) is refused in between, for a moment.
PERMISSION_WAIT_S = 5.0


@contextlib.contextmanager
def fail_fast_http() -> Iterator[None]:
    """While checking a server, fail in seconds instead of MLflow's minutes of retries."""
    saved = {
        k: os.environ.get(k)
        for k in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT")
    }
    os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] = "0"
    os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] = str(CHECK_TIMEOUT_S)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# Tracking-store schemes MLflow knows (a database URI may name its driver: postgresql+psycopg2).
SCHEMES = ("sqlite", "http", "https", "postgresql", "mysql", "mssql", "file", "databricks")


def check_scheme(uri: str) -> None:
    """TrackingError for a URI whose scheme no MLflow store handles (a plain path is a file store)."""
    scheme = urllib.parse.urlparse(uri).scheme
    if scheme and scheme.split("+")[0] not in SCHEMES:
        raise TrackingError(
            f"cannot use tracking store {uri!r}: unknown scheme {scheme!r}; use e.g. "
            "sqlite:////abs/path/mlflow.db or http://host:port (an MLflow server); "
            f"known schemes: {', '.join(SCHEMES)}"
        )


CREDENTIALS_ENV = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD")


def check_no_credentials(uri: str) -> None:
    """TrackingError for a URI that carries a user name or password (``http://user:pw@host``):
    the URI is logged with the run (a param, the job's log), so credentials go in MLflow's
    environment variables :data:`CREDENTIALS_ENV` instead."""
    parts = urllib.parse.urlparse(uri)
    if parts.scheme in ("http", "https") and (parts.username or parts.password):
        bare = parts._replace(netloc=parts.netloc.rsplit("@", 1)[1]).geturl()
        raise TrackingError(
            f"cannot use tracking store {bare!r} with a user name or password in its address: "
            "the address is logged with every run; set MLFLOW_TRACKING_USERNAME and "
            "MLFLOW_TRACKING_PASSWORD in the environment instead"
        )


def _timed_out(err: BaseException) -> bool:
    """Whether a store call failed because a server accepted the connection but did not answer
    in time (it is up but busy: urllib3's "Read timed out"), not because it refused the
    connection, could not be reached in time ("connect timeout") or could not be found."""
    return "read timed out" in str(err).lower()


def connect(uri: str, experiment: str) -> tuple[MlflowClient, str]:
    """A client on ``uri`` and the id of ``experiment`` (created if missing), or TrackingError.

    A server that refuses the connection (or a host that does not resolve) fails at once; one
    that accepts it but does not answer in :data:`CHECK_TIMEOUT_S` (busy: many jobs starting at
    once on a loaded machine) is asked again, :data:`CHECK_ATTEMPTS` times in all. With a SQLite
    store, a new experiment's artifacts go to ``mlartifacts/`` beside the database file; with a
    server, the server decides.
    """
    check_scheme(uri)
    check_no_credentials(uri)
    for attempt in range(1, CHECK_ATTEMPTS + 1):
        try:
            return _connect(uri, experiment)
        except TrackingError as err:
            if not _timed_out(err) or attempt == CHECK_ATTEMPTS:
                raise
            log.warning(
                "tracking store %s: no answer in %d s (attempt %d of %d), asking again",
                uri, CHECK_TIMEOUT_S, attempt, CHECK_ATTEMPTS,
            )  # fmt: skip
    raise AssertionError("unreachable")


def _connect(uri: str, experiment: str) -> tuple[MlflowClient, str]:
    """One try of :func:`connect`."""
    try:
        check_sqlite_file(uri)
        with store_lock(uri), fail_fast_http():
            client = MlflowClient(tracking_uri=uri)
            exp = _experiment_by_name(client, experiment)
            if exp is None:
                location = None
                if uri.startswith("sqlite:///"):
                    db = Path(uri.removeprefix("sqlite:///"))
                    location = (db.parent / "mlartifacts" / experiment).resolve().as_uri()
                try:
                    return client, _retry(
                        client.create_experiment, experiment, artifact_location=location
                    )
                except MlflowException as err:  # a server: another launch created it just now
                    if err.error_code != "RESOURCE_ALREADY_EXISTS":
                        raise
                    exp = _experiment_by_name(client, experiment)
                    if exp is None:
                        raise
            if exp.lifecycle_stage != "active":
                raise TrackingError(
                    f"MLflow experiment {experiment!r} in {uri} is deleted; restore it or pick another name"
                )
            return client, exp.experiment_id
    except TrackingError:
        raise
    except Exception as err:
        raise TrackingError(f"cannot use tracking store {uri!r}: {_one_line(err)}") from err


def _experiment_by_name(client: MlflowClient, name: str):
    """``client.get_experiment_by_name(name)``, asked again for :data:`PERMISSION_WAIT_S` while
    the server answers HTTP 403 (the experiment was created a moment ago and its creator's
    permission is not granted yet); a refusal that lasts longer is raised."""
    deadline = time.monotonic() + PERMISSION_WAIT_S
    while True:
        try:
            return _retry(client.get_experiment_by_name, name)
        except MlflowException as err:
            if "error code 403" not in str(err) or time.monotonic() >= deadline:
                raise
            time.sleep(0.25)


def _one_line(err: BaseException) -> str:
    """The gist of a store error in one line (MLflow and SQLAlchemy add pages of context)."""
    text = f"{err}"
    if "error code 401" in text:
        who = os.environ.get(CREDENTIALS_ENV[0])
        return (
            f"the server refused the login of user {who!r} (HTTP 401): check MLFLOW_TRACKING_PASSWORD"
            if who
            else "the server requires a login (HTTP 401): set MLFLOW_TRACKING_USERNAME and "
            "MLFLOW_TRACKING_PASSWORD in the environment"
        )
    if "error code 403" in text:
        who = os.environ.get(CREDENTIALS_ENV[0], "")
        return f"user {who!r} lacks the permission (HTTP 403): {text.strip().splitlines()[0][:200]}"
    for cause in (err, err.__cause__, err.__context__):
        if cause is not None and _timed_out(cause):  # up but busy (connect asks again)
            return "the server accepted the connection but did not answer in time (read timed out)"
        if cause is not None and "timed out" in str(cause).lower():
            return "no MLflow server answers there (the connection timed out)"
        if isinstance(cause, ConnectionError) or "Connection refused" in str(cause):
            return "no MLflow server answers there (Connection refused)"
        if cause is not None and "Max retries exceeded" in str(cause):
            return "no MLflow server answers there (no connection)"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return f"{type(err).__name__}: {first[:300]}"


def check_sqlite_file(uri: str) -> None:
    """TrackingError, before anything is written, for a SQLite URI whose path is a directory, a
    file that is not an SQLite database or cannot be read, or a location that is read-only."""
    if not uri.startswith("sqlite:///"):
        return
    db = Path(uri.removeprefix("sqlite:///"))
    where = f"cannot use tracking store {uri!r}"
    if db.is_dir():
        raise TrackingError(f"{where}: {db} is a directory, not an SQLite file")
    if db.exists():
        try:
            with open(db, "rb") as fh:
                head = fh.read(len(SQLITE_MAGIC))
        except OSError as err:
            raise TrackingError(f"{where}: {db} cannot be read ({err.strerror})") from err
        if head and head != SQLITE_MAGIC:
            raise TrackingError(f"{where}: {db} is not an SQLite database (nothing was written)")
        if not os.access(db, os.W_OK) or not os.access(db.parent, os.W_OK):
            raise TrackingError(f"{where}: {db} is read-only (the store needs to write)")
    elif db.parent.is_dir() and not os.access(db.parent, os.W_OK):
        raise TrackingError(f"{where}: folder {db.parent} is read-only (cannot create the store)")


class RunLog:
    """Writes one experiment run: params and tags once, metrics and artifacts per iteration."""

    def __init__(
        self, client: MlflowClient, run_id: str, last_logged_step: int = -1, token: str = ""
    ):
        self.client = client
        self.run_id = run_id
        self.last_logged_step = last_logged_step
        self.token = token  # the claim's token, carried by the run's lease

    @classmethod
    def create(
        cls,
        client: MlflowClient,
        experiment_id: str,
        name: str,
        tags: dict[str, str],
        params: dict[str, Any],
        token: str = "",
    ) -> RunLog:
        run = _retry(client.create_run, experiment_id, run_name=name, tags=tags)
        rl = cls(client, run.info.run_id, token=token)
        items = [Param(k, str(v)) for k, v in params.items()]
        try:
            for j in range(0, len(items), 100):  # MLflow takes at most 100 params per batch
                _retry(client.log_batch, rl.run_id, params=items[j : j + 100])
        except BaseException:
            rl.end(FAILED)  # never leave a half-created run RUNNING
            raise
        return rl

    @classmethod
    def reopen(
        cls, client: MlflowClient, run_id: str, tags: dict[str, str], token: str = ""
    ) -> RunLog:
        """Continue an interrupted run: status RUNNING again, metrics after the last logged step."""
        _retry(client.update_run, run_id, status=RUNNING)
        _retry(client.log_batch, run_id, tags=[RunTag(k, v) for k, v in tags.items()])
        history = _retry(client.get_metric_history, run_id, "target_mean")
        return cls(client, run_id, max((m.step for m in history), default=-1), token)

    def log_iteration(self, step: int, metrics: dict[str, float]) -> None:
        """All of one iteration's metrics in one call (skipped if a previous attempt logged them);
        the :class:`Heartbeat` renews the lease."""
        if step <= self.last_logged_step:
            return
        ts = int(time.time() * 1000)
        _retry(
            self.client.log_batch,
            self.run_id,
            metrics=[Metric(k, float(v), ts, step) for k, v in metrics.items()],
        )
        self.last_logged_step = step

    def set_tags(self, tags: dict[str, str]) -> None:
        _retry(self.client.log_batch, self.run_id, tags=[RunTag(k, v) for k, v in tags.items()])

    def log_file(self, local: Path, artifact_dir: str | None = None) -> None:
        _retry(self.client.log_artifact, self.run_id, str(local), artifact_dir)

    def log_dir(self, local: Path, artifact_dir: str) -> None:
        _retry(self.client.log_artifacts, self.run_id, str(local), artifact_dir)

    def log_tensors(self, obj: dict, artifact_path: str) -> None:
        """``torch.save`` a dict of tensors / numbers and log it as ``artifact_path``."""
        import torch  # only where tensors are written (the analysis imports this module too)

        with tempfile.TemporaryDirectory() as tmp:
            local = Path(tmp) / Path(artifact_path).name
            torch.save(obj, local)
            self.log_file(local, str(Path(artifact_path).parent))

    def log_arrays(self, arrays: dict[str, np.ndarray], artifact_path: str) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(tmp) / Path(artifact_path).name
            np.savez(local, **arrays)
            self.log_file(local, str(Path(artifact_path).parent))

    def log_dataset(self, name: str, digest: str, source: str, arrays: dict[str, Any]) -> None:
        """The dataset as the run's MLflow dataset input (context ``training``): its name, digest,
        source and the shapes and dtypes of its arrays (the run page's "Datasets")."""
        import mlflow.data  # pandas and the data module: only where a run logs its data
        from mlflow.entities import DatasetInput, InputTag

        with warnings.catch_warnings():  # "the source can be interpreted in multiple ways"
            warnings.simplefilter("ignore", UserWarning)
            dataset = mlflow.data.from_numpy(arrays, source=source, name=name, digest=digest)
        entity = dataset._to_mlflow_entity()
        inputs = [DatasetInput(entity, [InputTag("mlflow.data.context", "training")])]
        _retry(self.client.log_inputs, self.run_id, inputs)

    def load_tensors(self, artifact_path: str) -> dict | None:
        """A dict saved by :meth:`log_tensors`, or None if the run has no such artifact."""
        with tempfile.TemporaryDirectory() as tmp:
            try:
                local = _retry(self.client.download_artifacts, self.run_id, artifact_path, tmp)
            except (MlflowException, OSError):
                return None
            import torch

            try:
                return torch.load(local, weights_only=True)
            except Exception as err:  # e.g. a copy cut short by SIGKILL: start the run over
                log.warning("run %s: cannot read %s (%s)", self.run_id, artifact_path, err)
                return None

    def end(self, status: str) -> None:
        """End the run with ``status`` and release its lease (the status first: a run that is
        RUNNING never shows a released lease, which would let another launch take it over). A
        termination signal waits for both."""
        with _store_call():
            _retry(self.client.set_terminated, self.run_id, status)
            try:
                _retry(
                    self.client.set_tag, self.run_id, LEASE_TAG,
                    lease_value(token=self.token, released=True),
                )  # fmt: skip
            except Exception as err:  # the lease then goes stale on its own
                log.warning("run %s: lease not released (%s)", self.run_id, err)


def key_runs(client: MlflowClient, experiment_id: str, run_key: str) -> list:
    """The runs with this key (``mlflow.entities.Run``), newest first, without those withdrawn
    by a launch that lost a claim (tag :data:`LOST_TAG`)."""
    runs = _retry(
        client.search_runs,
        [experiment_id],
        filter_string=f"tags.run_key = '{run_key}'",
        order_by=["attributes.start_time DESC"],
    )
    return [r for r in runs if LOST_TAG not in r.data.tags]


def find_run(client: MlflowClient, experiment_id: str, run_key: str):
    """The run with this key (an ``mlflow.entities.Run``): a FINISHED one first, else the newest;
    None if there is none."""
    runs = key_runs(client, experiment_id, run_key)
    if not runs:
        return None
    finished = [r for r in runs if r.info.status == FINISHED]
    return finished[0] if finished else runs[0]


# -- one live run per config ------------------------------------------------------------------
@dataclass(frozen=True)
class JobInfo:
    """What the launcher knows about this job (filled by the entry point)."""

    name: str = "defaults"  # run name, from the overrides
    sweep_dir: str = ""  # the Hydra sweep (or run) output folder
    job_num: int = 0
    hydra_dir: Path | None = None  # the job's .hydra folder, logged as an artifact
    log_file: Path | None = None  # the job's log file, logged as the artifact logs/ at the end
    command: str = ""  # the command that runs this job alone (said when it is interrupted)
    tags: tuple[tuple[str, str], ...] = ()  # more tags of its run (a search's study and trial)


@dataclass(frozen=True)
class Claim:
    """What :func:`claim` decided: a FINISHED run to skip, or the run this launch now holds
    (``resumed_from``: the status it continues from, None for a new run)."""

    run_log: RunLog
    skipped: bool = False
    resumed_from: str | None = None


def claim(
    client, experiment_id: str, uri: str, key: str, resume: str, job: JobInfo, tags: dict,
    params: dict, poll_s: float = 5.0, settle_s: float = CLAIM_SETTLE_S,
) -> Claim:  # fmt: skip
    """Find the config's run and claim it:

    * FINISHED (``resume=auto|wait``): skip it; it joins this sweep (tag :func:`also_sweep_tag`);
    * under a fresh lease (RUNNING under another launch, or being claimed by one):
      :class:`LiveRunError` naming the run and the holder, or with ``resume=wait`` wait until
      the lease ends;
    * RUNNING with a stale lease, KILLED or FAILED: continue it (:meth:`RunLog.reopen`);
    * none (or ``resume=never``): a new run. Either way the lease is this process's, marked with
      a new claim token.

    With a SQLite store this happens under the store's file lock, so that two launches cannot
    both claim one config. A server has no such lock: there a claim is written first and decided
    ``settle_s`` seconds later, when every launch that found the same state has written its own:

    * a new run: of the key's RUNNING runs under fresh leases, the first created (start time,
      then run id) holds the config; every other launch withdraws its run (tag
      :data:`LOST_TAG`, ended KILLED, deleted);
    * a run to continue: the launch writes its lease first (the status as it was); the launch
      whose token the lease holds after ``settle_s`` (the last writer) continues the run.

    Every launch computes the same winner as long as each writes its claim less than
    ``settle_s`` after it read the state it acts on (one request's round trip). A launch that
    loses raises :class:`LiveRunError` naming the winner (``resume=wait``: waits for it).
    """
    settle = 0.0 if uri.startswith("sqlite:///") else settle_s
    while True:
        token = new_token()
        with store_lock(uri):  # a no-op for a server: its claims are decided by the tie-break
            run = find_run(client, experiment_id, key) if resume != "never" else None
            if run is None:
                lease = lease_value(token=token)
                run_log = RunLog.create(
                    client, experiment_id, job.name, {**tags, LEASE_TAG: lease}, params, token
                )
                if resume == "never" or settle <= 0:
                    return Claim(run_log)
                time.sleep(settle)
                first = _first_live_run(client, experiment_id, key, run_log.run_id)
                if first.info.run_id == run_log.run_id:
                    return Claim(run_log)
                _withdraw(run_log, first.info.run_id)
                rid, how = first.info.run_id, "was created by another launch at the same time"
                holder = describe_lease(first.data.tags.get(LEASE_TAG), time.time())
            else:
                rid, status = run.info.run_id, run.info.status
                if status == FINISHED:
                    log.info(
                        "skip %s: run %s with the same config and code already FINISHED "
                        "(resume=never reruns)", job.name, rid,
                    )  # fmt: skip
                    if job.sweep_dir and run.data.tags.get("sweep") != job.sweep_dir:
                        RunLog(client, rid).set_tags({also_sweep_tag(job.sweep_dir): job.sweep_dir})
                    return Claim(RunLog(client, rid), skipped=True)
                lease, now = run.data.tags.get(LEASE_TAG), time.time()
                how = f"is {status}" if status == RUNNING else f"({status}) is being claimed"
                if not lease_is_fresh(lease, now):
                    if settle > 0:  # a server: the last lease written wins
                        _retry(client.set_tag, rid, LEASE_TAG, lease_value(token=token))
                        time.sleep(settle)
                        lease = _retry(client.get_run, rid).data.tags.get(LEASE_TAG)
                        how = f"({status}) was claimed by another launch at the same time"
                    if settle <= 0 or lease_token(lease) == token:
                        run_log = RunLog.reopen(
                            client, rid,
                            {"sweep": job.sweep_dir, "job": str(job.job_num),
                             "host": socket.gethostname(), LEASE_TAG: lease_value(token=token)},
                            token,
                        )  # fmt: skip
                        return Claim(run_log, resumed_from=status)
                holder = describe_lease(lease, time.time())
        if resume != "wait":
            raise LiveRunError(
                f"{job.name}: run {rid} of this config {how}, held by {holder}: not "
                "touched (relaunch with resume=wait to wait for it, or resume=never for a "
                "separate run)"
            )
        log.info("wait %s: run %s %s, held by %s", job.name, rid, how, holder)
        time.sleep(poll_s)


def _first_live_run(client, experiment_id: str, key: str, mine: str):
    """Of the key's RUNNING runs under fresh leases (and ``mine``), the first created: the one
    that holds the config when launches created runs at the same time."""
    now = time.time()
    live = [
        r
        for r in key_runs(client, experiment_id, key)
        if r.info.status == RUNNING
        and (r.info.run_id == mine or lease_is_fresh(r.data.tags.get(LEASE_TAG), now))
    ]
    if not any(r.info.run_id == mine for r in live):  # not yet visible: read it by id
        live.append(_retry(client.get_run, mine))
    return min(live, key=lambda r: (r.info.start_time, r.info.run_id))


def _withdraw(run_log: RunLog, winner: str) -> None:
    """A run that lost the tie-break to ``winner``: tagged (so no search counts it), ended
    KILLED and deleted (best effort: the tag alone keeps it out of every later claim)."""
    run_log.set_tags({LOST_TAG: winner})
    run_log.end(KILLED)
    try:
        _retry(run_log.client.delete_run, run_log.run_id)
    except Exception as err:  # e.g. a server where this user may edit but not delete
        log.warning("run %s: withdrawn but not deleted (%s)", run_log.run_id, err)
