"""The peers: other libraries' offline algorithms on exactly the transitions of a qmax run,
scored by our evaluator and logged beside the qmax runs.

Three steps, two environments (d3rlpy 2.8.1 pins Gymnasium 1.0, so it lives in ``.venv-peers``):

1. :func:`export` (here): the transitions of a composed config, obtained as a run obtains them
   (:func:`qmax.data.sources.prepare`: any dataset source), written to ``DIR/transitions.npz``
   (``s_t (N, d)``, ``a_t (N,)``, ``r_t (N,)``, ``s_tp1 (N, d)``, ``terminal_t (N,)``,
   ``episode_start (N,)`` = :func:`qmax.data.episode_starts`) and ``DIR/dataset.json`` (the
   config's overrides, the dataset's params and tags as a run logs them, the environment, the
   transitions' SHA-256);
2. training (``.venv-peers``, ``src/d3rlpy_peers.py``): a *policy folder* per algorithm and seed,
   ``DIR/policies/<algorithm>_seed<k>/``: ``manifest.json`` and one TorchScript policy per
   checkpoint (states ``(B, d)`` float32 -> greedy actions ``(B,)`` int64);
3. :func:`score` (here): every checkpoint's policy on the environment's equations from the same
   start states as the qmax runs (``eval.episodes`` draws of ``eval.seed``, ``eval.steps``
   steps, the environment's success criterion), logged as one MLflow run per policy folder in
   the qmax runs' experiment: tags ``mode`` (e.g. ``d3rlpy-dqn``), :data:`PEER_TAG`, the
   dataset's tags; params ``dataset.*``, ``env.*``, ``eval.*`` as a qmax run logs them and
   ``peer.*`` (algorithm, budget, the library's full config); metrics ``success_rate``,
   ``mean_episode_length``, ``time_eval_s`` and ``time_train_s`` with ``step`` = the checkpoint's
   gradient steps. The analysis lists them beside the qmax runs on the same data
   (:func:`qmax.analysis.peer_runs`).

A peer has no offline selection metric of the paper's kind: the analysis reports its final
checkpoint and its best checkpoint in hindsight (an upper bound).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from qmax import envs
from qmax.choices import PEER_TAG, PROJECT_ROOT
from qmax.data import Transitions, cache, episode_starts, sources, user_data
from qmax.experiment import tracking
from qmax.experiment.config import QmaxConfig, flatten, is_identity_key, run_name
from qmax.experiment.config import params as run_params_of
from qmax.experiment.identity import code_version, identity_tags
from qmax.method.evaluate import EvalResult, evaluate, in_gymnasium, settled_episodes
from qmax.method.rollout import Transition
from qmax.models import EquationsModel
from qmax.models.learned.angles import wrap_columns

log = logging.getLogger(__name__)

EXPORT_FORMAT = 1  # transitions.npz + dataset.json (src/d3rlpy_peers.py reads the same number)
MANIFEST_FORMAT = 1  # a policy folder's manifest.json (written by src/d3rlpy_peers.py)
TRANSITIONS_FILE = "transitions.npz"
DATASET_FILE = "dataset.json"
MANIFEST_FILE = "manifest.json"
ARRAYS = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t", "episode_start")
MANIFEST_KEYS = ("format", "library", "algorithm", "mode", "seed", "n_steps", "checkpoint_every",
                 "config", "dataset", "checkpoints", "finished")  # fmt: skip
# the params of a qmax run that say which data and which evaluation: a peer logs them too
IDENTITY_PREFIXES = ("dataset.", "env.")
EVAL_PREFIX = "eval."


class PeerError(RuntimeError):
    """A peer cannot be exported, read or scored: the message names the file and the problem."""


class UnfinishedTraining(PeerError):
    """The policy folder's training has not finished (still running, or stopped early)."""


# -- export ----------------------------------------------------------------------------------------
def transitions_sha256(data: Transitions) -> str:
    """SHA-256 of the transitions with their episode starts (:func:`qmax.data.episode_starts`):
    what a peer was trained on, checked again when it is scored."""
    tr = Transitions(
        data.s_t, data.a_t, data.r_t, data.s_tp1, data.terminal_t, episode_starts(data)
    )
    return user_data.digest(tr)


def dataset_params(plain: Mapping) -> dict[str, str]:
    """The params of a run of ``plain`` (the resolved config) that name its data: ``dataset.*``
    and ``env.*`` (without the where-it-goes keys such as ``dataset.cache_dir``), as strings, as
    the run logs them."""
    return {
        k: str(v)
        for k, v in run_params_of(dict(plain)).items()
        if k.startswith(IDENTITY_PREFIXES) and is_identity_key(k)
    }


def eval_params(plain: Mapping) -> dict[str, str]:
    """The ``eval.*`` params of a run of ``plain``, as strings, as the run logs them (an added
    key left unset is not logged)."""
    return {k: str(v) for k, v in run_params_of(dict(plain)).items() if k.startswith(EVAL_PREFIX)}


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=path.suffix, delete=False) as fh:
        tmp = Path(fh.name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # a temporary file is private; the export is not
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def export_arrays(data: Transitions) -> dict[str, np.ndarray]:
    """The arrays of ``transitions.npz``: the transitions and their episode starts."""
    return {
        "s_t": data.s_t.numpy(), "a_t": data.a_t.numpy(), "r_t": data.r_t.numpy(),
        "s_tp1": data.s_tp1.numpy(), "terminal_t": data.terminal_t.numpy(),
        "episode_start": episode_starts(data).numpy(),
    }  # fmt: skip


def export(c: QmaxConfig, plain: Mapping, overrides: Sequence[str], out_dir: Path) -> dict:
    """Write the transitions of a run of ``c`` (``plain``: its resolved config, composed from
    ``overrides``) to ``out_dir``; returns the identity written to ``dataset.json``."""
    prep = sources.prepare(sources.Request.of(c))
    data, env, digest = prep.load(), prep.env, prep.user_sha256
    out_dir = Path(out_dir)
    arrays = export_arrays(data)
    npz = out_dir / TRANSITIONS_FILE
    _atomic_write(npz, lambda tmp: np.savez(str(tmp), **arrays))  # tmp ends in .npz
    identity = {
        "format": EXPORT_FORMAT,
        "overrides": list(overrides),
        "env": {
            "name": env.name,
            "state_dim": env.state_dim,
            "n_actions": env.n_actions,
            "state_names": list(env.state_names),
            "action_names": list(env.action_names),
            "success": env.success,
            # a continuous action's candidates (qmax.envs.grid): the peers train on the box
            # actions action_values[a_t] (continuous algorithms), scored on the box
            **({"action_values": list(env.action_values)} if env.action_values else {}),
        },  # fmt: skip
        "params": dataset_params(plain),
        "tags": {
            "env": env.name,
            "dataset": str(c.dataset.name),
            **({"dataset_sha256": digest} if digest else {}),
        },  # fmt: skip
        "transitions": len(data),
        "episodes": int(arrays["episode_start"].sum()),
        "terminal_transitions": int(arrays["terminal_t"].sum()),
        "transitions_sha256": transitions_sha256(data),
        "npz_sha256": cache.sha256(npz),
    }
    text = json.dumps(identity, indent=2, sort_keys=True) + "\n"
    _atomic_write(out_dir / DATASET_FILE, lambda tmp: tmp.write_text(text))
    return identity


# -- policy folders ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Checkpoint:
    step: int  # gradient steps of training so far
    path: Path  # the TorchScript policy
    train_seconds: float  # training wall time up to this checkpoint


@dataclass(frozen=True)
class PolicyFolder:
    """A checked policy folder: its manifest and checkpoints (in step order)."""

    folder: Path
    manifest: dict
    checkpoints: tuple[Checkpoint, ...]

    @property
    def identity(self) -> dict:
        """The export's ``dataset.json`` the peer was trained on (kept in the manifest)."""
        return self.manifest["dataset"]


def policy_folders(path: Path) -> list[Path]:
    """``path`` itself when it holds a ``manifest.json``, else the policy folders of an export
    (``path/policies/*/manifest.json``), sorted; :class:`PeerError` when there are none."""
    path = Path(path)
    if (path / MANIFEST_FILE).is_file():
        return [path]
    found = sorted(p.parent for p in (path / "policies").glob(f"*/{MANIFEST_FILE}"))
    if not found:
        what = "no such folder" if not path.exists() else "neither a manifest.json nor policies/*/"
        raise PeerError(
            f"{path}: {what} (a policy folder holds manifest.json and policy_step_NNNNNN.pt, "
            "written by src/d3rlpy_peers.py train)"
        )
    return found


def load_policy(
    path: Path, state_dim: int, n_actions: int, bounds: tuple[float, float] | None = None
) -> torch.jit.ScriptModule:
    """The TorchScript policy at ``path``, checked on a batch of states: ``(B, state_dim)``
    float32 in, ``(B,)`` integer actions in ``[0, n_actions)`` out; with ``bounds`` (a
    continuous algorithm's policy on a continuous action), box actions ``(B,)`` or ``(B, 1)``
    in ``[low, high]`` out."""
    if not path.is_file():
        raise PeerError(f"{path}: no such policy file (listed in its folder's manifest.json)")
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as err:
        raise PeerError(f"{path}: not a TorchScript policy ({type(err).__name__}: {err})") from None
    probe = torch.zeros((3, state_dim), dtype=torch.float32)
    probe[1] += 0.01
    probe[2] -= 0.01
    try:
        with torch.inference_mode():
            out = module(probe)
    except Exception as err:
        raise PeerError(
            f"{path}: the policy fails on states of shape (3, {state_dim}) float32 "
            f"({type(err).__name__}: {str(err).strip().splitlines()[0][:200]})"
        ) from None
    if not isinstance(out, torch.Tensor) or out.reshape(-1).shape != (3,):
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise PeerError(f"{path}: 3 states gave {shape}, not 3 actions (a greedy policy)")
    if bounds is not None:
        low, high = bounds
        slack = 1e-5 * (high - low)  # the action scaler's float32 rounding
        if not out.is_floating_point() or bool(
            ((out < low - slack) | (out > high + slack) | ~torch.isfinite(out)).any()
        ):
            raise PeerError(
                f"{path}: the policy's actions {out.reshape(-1).tolist()} ({out.dtype}) are not "
                f"box actions in [{low}, {high}]"
            )
        return module
    if out.is_floating_point() or bool(((out < 0) | (out >= n_actions)).any()):
        raise PeerError(
            f"{path}: the policy's actions {out.reshape(-1).tolist()} ({out.dtype}) are not "
            f"integers in [0, {n_actions})"
        )
    return module


def read_policy_folder(folder: Path) -> PolicyFolder:
    """The manifest and checkpoints of a policy folder, every policy loaded and checked."""
    folder = Path(folder)
    mpath = folder / MANIFEST_FILE
    if not mpath.is_file():
        raise PeerError(f"{folder}: no {MANIFEST_FILE} (not a policy folder)")
    try:
        manifest = json.loads(mpath.read_text())
    except ValueError as err:
        raise PeerError(f"{mpath}: not JSON ({err})") from None
    if not isinstance(manifest, dict):
        raise PeerError(f"{mpath}: not a JSON object")
    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise PeerError(f"{mpath}: no {', '.join(missing)}")
    if manifest["format"] != MANIFEST_FORMAT:
        raise PeerError(
            f"{mpath}: format {manifest['format']!r}, this code reads {MANIFEST_FORMAT}"
        )
    if not manifest["finished"]:
        raise UnfinishedTraining(
            f"{mpath}: the training did not finish ({len(manifest['checkpoints'])} checkpoints "
            "so far: still training, or stopped early; then train again)"
        )
    ident = manifest["dataset"]
    try:
        state_dim, n_actions = int(ident["env"]["state_dim"]), int(ident["env"]["n_actions"])
        checkpoints = tuple(
            sorted(
                (
                    Checkpoint(int(cp["step"]), folder / cp["file"], float(cp["train_seconds"]))
                    for cp in manifest["checkpoints"]
                ),
                key=lambda cp: cp.step,
            )
        )
    except (KeyError, TypeError, ValueError) as err:
        raise PeerError(f"{mpath}: unreadable dataset or checkpoints entry ({err!r})") from None
    if not checkpoints:
        raise PeerError(f"{mpath}: no checkpoints")
    for cp in checkpoints:
        load_policy(cp.path, state_dim, n_actions, box_bounds(ident))
    return PolicyFolder(folder, manifest, checkpoints)


def box_bounds(identity: Mapping) -> tuple[float, float] | None:
    """The box ``[low, high]`` of an export of a continuous action (its candidates' first and
    last), else None."""
    values = identity.get("env", {}).get("action_values")
    return (float(values[0]), float(values[-1])) if values else None


# -- scoring ---------------------------------------------------------------------------------------
def as_policy(module: torch.jit.ScriptModule) -> Callable[[torch.Tensor], torch.Tensor]:
    """The evaluator's policy of a peer's module: internal states (E, d) float64 -> actions (E,)
    int64 (the states rounded to float32 once, as the peer saw its data)."""

    def policy(s: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return module(s.to(torch.float32)).reshape(-1).to(torch.int64)

    return policy


def as_box_policy(module: torch.jit.ScriptModule) -> Callable[[torch.Tensor], torch.Tensor]:
    """A continuous algorithm's policy: internal states (E, d) float64 -> box actions (E,)
    float64 (the states rounded to float32 once; the action is sent as float32, as Gymnasium
    would be)."""

    def policy(s: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return module(s.to(torch.float32)).reshape(-1).to(torch.float64)

    return policy


def box_model(env: envs.Env) -> Callable:
    """The equations of a continuous action's env at any box action ``u``, on the grid view's
    state (``env``: its periodic variables wrapped as the view wraps them): ``(s (N, d), u (N,))
    -> Transition``, for scoring a continuous algorithm's policy."""
    box = envs.CONTINUOUS[env.name]

    def model(s: torch.Tensor, u: torch.Tensor) -> Transition:
        s_tp1 = wrap_columns(box.step(s, u), env.periodic)
        return Transition(s_tp1=s_tp1, r_t=box.reward(s, u, s_tp1), terminal_t=env.terminal(s_tp1))

    return model


def start_states(env: envs.Env, c: QmaxConfig) -> torch.Tensor:
    """The evaluation's start states, those of every qmax run of ``c``: ``eval.episodes`` draws
    from the reset distribution with ``eval.seed`` (:func:`qmax.loop.run_loop`'s)."""
    return env.reset_states(c.eval.episodes, torch.Generator().manual_seed(c.eval.seed))


def score_policy(module, env: envs.Env, c: QmaxConfig, box: bool = False) -> EvalResult:
    """Success rate and mean episode length of a peer's policy: qmax's evaluator
    (:func:`qmax.method.evaluate.evaluate`) on ``env``'s equations from :func:`start_states`, for
    ``eval.steps`` steps, by the environment's success criterion. ``box``: a continuous
    algorithm's policy, its box actions stepped by :func:`box_model`."""
    if box:
        policy, model, starts = as_box_policy(module), box_model(env), start_states(env, c)
        if env.success == "upright":
            return settled_episodes(
                policy, model, starts, c.eval.steps, env.settled, env.settle_steps
            )
        return evaluate(policy, model, starts, c.eval.steps, success=env.success)
    if env.observed:  # a problem known only through Gymnasium: qmax's evaluation of it there
        seeds = torch.arange(c.eval.seed, c.eval.seed + c.eval.episodes, dtype=torch.int64)
        return in_gymnasium(as_policy(module), env.gym_id, seeds, c.eval.steps, env.success_return)
    return evaluate(
        as_policy(module), EquationsModel(env), start_states(env, c), c.eval.steps,
        success=env.success,
    )  # fmt: skip


def check_config(pf: PolicyFolder, c: QmaxConfig, plain: Mapping) -> None:
    """:class:`PeerError` unless ``c`` can score ``pf``: a simulator, and the dataset params the
    peer was trained on (score's overrides may change the evaluation, not the data)."""
    if not c.eval.simulator or c.env.name == envs.NONE:
        raise PeerError(
            f"{pf.folder}: scoring needs an environment with equations and eval.simulator=true "
            f"(the config has env={c.env.name}, eval.simulator={c.eval.simulator})"
        )
    now, then = dataset_params(plain), pf.identity["params"]
    changed = sorted(k for k in set(now) | set(then) if now.get(k) != then.get(k))
    if changed:
        diff = ", ".join(f"{k}: {then.get(k)!r} -> {now.get(k)!r}" for k in changed)
        raise PeerError(
            f"{pf.folder}: the config's dataset is not the one the peer was trained on ({diff}); "
            "score overrides may change eval.* and tracking.*, not the data"
        )


def flat_params(prefix: str, tree: Mapping) -> dict[str, str]:
    """``{"a": {"b": 1}}`` -> ``{"<prefix>a.b": "1"}`` (lists as JSON)."""
    out = {}
    for k, v in flatten(dict(tree)).items():
        out[f"{prefix}{k}"] = json.dumps(v) if isinstance(v, list | dict) else str(v)
    return out


def run_params(pf: PolicyFolder, plain: Mapping) -> dict[str, str]:
    """A peer run's params: the dataset, env and eval params as a qmax run logs them, ``seed``,
    and ``peer.*``: the algorithm, the budget, what ``--param`` changed, the library's full
    config (``peer.config.*``) and the conversion's counts (``peer.conversion.*``)."""
    m = pf.manifest
    return {
        **dataset_params(plain),
        **eval_params(plain),
        "seed": str(m["seed"]),
        "peer.library": str(m["library"]),
        "peer.version": str(m.get("d3rlpy_version", "")),
        "peer.algorithm": str(m["algorithm"]),
        "peer.n_steps": str(m["n_steps"]),
        "peer.checkpoint_every": str(m["checkpoint_every"]),
        "peer.threads": str(m.get("threads", "")),
        "peer.params": json.dumps(m.get("params", {}), sort_keys=True),
        **flat_params("peer.config.", m["config"]),
        **flat_params("peer.conversion.", m.get("conversion", {})),
    }


def run_key(pf: PolicyFolder, plain: Mapping, version: str) -> str:
    """The identity of a peer's scoring: its policies' bytes, its manifest's training facts, the
    transitions, the evaluation and the evaluator's code version. Scoring the same folder with
    the same evaluation again finds the FINISHED run and skips."""
    m = pf.manifest
    ident = {
        "policies": {str(cp.step): cache.sha256(cp.path) for cp in pf.checkpoints},
        "training": {
            k: m.get(k)
            for k in (
                "library",
                "algorithm",
                "seed",
                "n_steps",
                "checkpoint_every",
                "params",
                "config",
            )
        },  # fmt: skip
        # a named variant (d3rlpy_peers.py --variant) is its own series, even with the same settings
        **({"variant": m["variant"]} if m.get("variant") else {}),
        "transitions_sha256": pf.identity.get("transitions_sha256"),
        "eval": eval_params(plain),
        "env": pf.identity["env"]["name"],
        "code_version": version,
    }
    blob = json.dumps(ident, sort_keys=True, default=str)
    return "peer-" + hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Scored:
    """What :func:`score` did with one policy folder."""

    folder: Path
    run_id: str
    skipped: bool  # a FINISHED run of the same key was already there
    results: dict[int, EvalResult]  # step -> result (empty when skipped)


def trained_data(pf: PolicyFolder, c: QmaxConfig):
    """``(prepared source, transitions, env)`` of ``c``, obtained as a run obtains them, which
    must be the transitions ``pf``'s peer was trained on (:class:`PeerError` otherwise)."""
    prep = sources.prepare(sources.Request.of(c))
    data, env = prep.load(), prep.env
    got = transitions_sha256(data)
    if got != pf.identity.get("transitions_sha256"):
        raise PeerError(
            f"{pf.folder}: the config's transitions (SHA-256 {got[:12]}) are not those the peer "
            f"was trained on ({str(pf.identity.get('transitions_sha256'))[:12]}); export and "
            "train again"
        )
    return prep, data, env


def score(
    pf: PolicyFolder,
    c: QmaxConfig,
    plain: Mapping,
    overrides: Sequence[str] = (),
    *,
    say: Callable[[str], None] = log.info,
) -> Scored:
    """Score every checkpoint of ``pf`` under ``c`` (composed from the export's overrides and
    ``overrides``) and log one MLflow run into ``c``'s store and experiment (see the module
    docstring). The data are obtained again from ``c`` and must be the transitions the peer was
    trained on. Nothing is logged before every checkpoint is scored."""
    check_config(pf, c, plain)
    torch.set_num_threads(c.threads)
    uri = tracking.resolve_uri(c.tracking.uri, PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, c.tracking.experiment)
    version = code_version()
    key = run_key(pf, plain, version)
    found = tracking.find_run(client, experiment_id, key)
    if found is not None and found.info.status == tracking.FINISHED:
        say(f"{pf.folder}: already scored (MLflow run {found.info.run_id}), skipped")
        return Scored(pf.folder, found.info.run_id, True, {})

    prep, data, env = trained_data(pf, c)
    m = pf.manifest
    results, rows = {}, []
    bounds = box_bounds(pf.identity)
    for cp in pf.checkpoints:
        module = load_policy(cp.path, env.state_dim, env.n_actions, bounds)
        t0 = time.perf_counter()
        res = score_policy(module, env, c, box=bounds is not None)
        t_eval = time.perf_counter() - t0
        results[cp.step] = res
        rows.append(
            (cp.step, {"success_rate": res.success_rate, "mean_episode_length":
                       res.mean_episode_length, "time_eval_s": t_eval,
                       "time_train_s": cp.train_seconds,
                       **({} if res.mean_return is None else {"mean_return": res.mean_return})})
        )  # fmt: skip
        say(
            f"{m['mode']} seed {m['seed']} step {cp.step}: success {res.success_rate:.3f}, mean "
            f"length {res.mean_episode_length:.1f} ({t_eval:.1f} s)"
        )
    tags = {
        "mode": str(m["mode"]),
        "seed": str(m["seed"]),
        **identity_tags(env, str(c.dataset.name), prep.tags, key, version),
        PEER_TAG: str(m["library"]),
        "peer_algorithm": str(m.get("algorithm_class", m["algorithm"])),
        "peer_folder": str(pf.folder.resolve()),
    }
    data_name = run_name(list(pf.identity.get("overrides", [])) + list(overrides))
    name = f"{m['mode']} seed={m['seed']}" + ("" if data_name == "defaults" else f" {data_name}")
    run_log = tracking.RunLog.create(client, experiment_id, name, tags, run_params(pf, plain))
    try:
        for step, metrics in rows:
            run_log.log_iteration(step, metrics)
        run_log.log_file(pf.folder / MANIFEST_FILE, "peer")
        for cp in pf.checkpoints:
            run_log.log_file(cp.path, "peer/policies")
    except BaseException as err:
        run_log.set_tags({"error": f"{type(err).__name__}: {err}"[:4000]})
        run_log.end(tracking.FAILED)
        raise
    run_log.end(tracking.FINISHED)
    say(
        f"{pf.folder}: MLflow run {run_log.run_id} ({tracking.ui_url(uri, experiment_id, run_log.run_id)})"
    )
    return Scored(pf.folder, run_log.run_id, False, results)


# -- the offline judge -------------------------------------------------------------------------------
JUDGE_TAG = "judge"  # the judge's model and scale (JSON), on a judged peer run


def judge_settings(c: QmaxConfig, plain: Mapping) -> str:
    """What a judgement depends on besides the policies and the data: the learned model's
    settings, the rollout horizon and discount (``policy_value``'s scale) and ``eval.steps``
    (``model_survival``'s), as JSON (the tag :data:`JUDGE_TAG`)."""
    what = {
        "dynamics": {k: v for k, v in dict(plain["dynamics"]).items() if v is not None},
        "horizon": c.rollout.horizon, "gamma": c.rollout.gamma, "steps": c.eval.steps,
    }  # fmt: skip
    return json.dumps(what, sort_keys=True, default=str)


def scored_run(client, experiment_id: str, pf: PolicyFolder, plain: Mapping):
    """The FINISHED scoring of ``pf`` under the evaluation of ``plain``, by whatever code
    version it was scored (its key recomputed with the run's own ``code_version`` tag): the run
    whose policies, training, transitions and evaluation are these; None if there is none."""
    folder = str(pf.folder.resolve()).replace("'", "\\'")
    runs = client.search_runs(
        [experiment_id], filter_string=f"tags.peer_folder = '{folder}'", max_results=1000
    )
    for run in runs:
        version = run.data.tags.get("code_version", "")
        if run.info.status == tracking.FINISHED and run.data.tags.get("run_key") == run_key(
            pf, plain, version
        ):
            return run
    return None


def scored_run_of(pf: PolicyFolder, c: QmaxConfig, plain: Mapping):
    """``(client, run)``: :func:`scored_run` of ``pf`` in the store and experiment of ``c``;
    :class:`PeerError` where it was not scored under this evaluation (what the judge and the FQE
    estimates are logged into)."""
    uri = tracking.resolve_uri(c.tracking.uri, PROJECT_ROOT)
    client, experiment_id = tracking.connect(uri, c.tracking.experiment)
    found = scored_run(client, experiment_id, pf, plain)
    if found is None:
        raise PeerError(
            f"{pf.folder}: not scored in experiment {c.tracking.experiment!r} of {uri} under "
            "this evaluation (no finished scoring of it): run `python src/peers.py score` with "
            "the same overrides first"
        )
    return client, found


def judge(
    pf: PolicyFolder, c: QmaxConfig, plain: Mapping, *, say: Callable[[str], None] = log.info
) -> str:
    """The offline judge on a scored peer run (:mod:`qmax.interop.judge`): every checkpoint of
    ``pf`` scored by ``policy_value`` and ``model_survival`` on the learned model of ``c``
    (``dynamics=learned``: the model a qmax run of ``c`` fits, from the cache where it has), and
    logged into the policy folder's scored run (:func:`scored_run`: the same policies and
    evaluation, scored by any code version) at the checkpoints' steps, with ``time_judge_s`` and the tag :data:`JUDGE_TAG`.
    A run judged with the same settings is skipped; returns the run id."""
    from qmax.interop.judge import judge as judge_policy
    from qmax.models import builders

    check_config(pf, c, plain)
    if c.dynamics.name != "learned":
        raise PeerError(
            f"{pf.folder}: the judge needs dynamics=learned (the model a qmax run fits on these "
            f"data), the config has dynamics={c.dynamics.name}"
        )
    torch.set_num_threads(c.threads)
    client, found = scored_run_of(pf, c, plain)
    run_id, settings = found.info.run_id, judge_settings(c, plain)
    if found.data.tags.get(JUDGE_TAG) == settings:
        say(f"{pf.folder}: already judged with these settings (MLflow run {run_id}), skipped")
        return run_id
    if box_bounds(pf.identity) is not None:
        raise PeerError(
            f"{pf.folder}: a continuous algorithm's policy (box actions): the judge scores "
            "discrete peers only (the learned model takes the candidates' index)"
        )
    _, data, env = trained_data(pf, c)
    model = builders.build(c.dynamics, env, data, c.dataset.cache_dir, c.seed)
    rows = []
    for cp in pf.checkpoints:
        module = load_policy(cp.path, env.state_dim, env.n_actions)
        t0 = time.perf_counter()
        j = judge_policy(
            as_policy(module), model, data, env, c.rollout.horizon, c.rollout.gamma, c.eval.steps
        )
        seconds = time.perf_counter() - t0
        metrics = {"policy_value": j.policy_value, "time_judge_s": seconds}
        if j.model_survival is not None:
            metrics["model_survival"] = j.model_survival
        rows.append((cp.step, metrics))
        survival = "" if j.model_survival is None else f", model_survival {j.model_survival:.3f}"
        say(
            f"{pf.manifest['mode']} seed {pf.manifest['seed']} step {cp.step}: policy_value "
            f"{j.policy_value:.3f}{survival} ({seconds:.1f} s)"
        )
    for step, metrics in rows:  # nothing is logged before every checkpoint is judged
        for name, value in metrics.items():
            client.log_metric(run_id, name, value, step=step)
    client.set_tag(run_id, JUDGE_TAG, settings)
    return run_id


# -- d3rlpy's own judge: fitted Q evaluation ------------------------------------------------------
FQE_FILE = "fqe.json"  # written into a policy folder by src/d3rlpy_peers.py fqe
FQE_TAG = "fqe"  # the FQE settings (JSON), on a peer run whose estimates are logged
FQE_METRIC = "fqe_estimate"  # d3rlpy's estimate of the checkpoint's value, at its step


def read_fqe(pf: PolicyFolder) -> dict:
    """``pf``'s ``fqe.json`` (d3rlpy's ``DiscreteFQE`` estimates, ``src/d3rlpy_peers.py fqe``),
    checked to cover exactly the folder's checkpoints; :class:`PeerError` naming what is wrong."""
    path = pf.folder / FQE_FILE
    if not path.is_file():
        raise PeerError(
            f"{pf.folder}: no {FQE_FILE} (run `python src/peers.py fqe` on it: d3rlpy's FQE in "
            ".venv-peers)"
        )
    try:
        found = json.loads(path.read_text())
        steps = [int(cp["step"]) for cp in found["checkpoints"]]
        estimates = [float(cp["estimate"]) for cp in found["checkpoints"]]
        settings = found["settings"]
    except (ValueError, KeyError, TypeError) as err:
        raise PeerError(f"{path}: unreadable ({err!r})") from None
    want = [cp.step for cp in pf.checkpoints]
    if sorted(steps) != want:
        raise PeerError(
            f"{path}: estimates for steps {sorted(steps)}, the folder's checkpoints are at {want} "
            "(an interrupted estimate: run `python src/peers.py fqe` again)"
        )
    if not all(np.isfinite(estimates)):
        raise PeerError(f"{path}: a non-finite estimate: {estimates}")
    return {"settings": settings, "estimates": dict(zip(steps, estimates, strict=True))}


def log_fqe(
    pf: PolicyFolder, c: QmaxConfig, plain: Mapping, *, say: Callable[[str], None] = log.info
) -> str:
    """d3rlpy's FQE estimates of ``pf``'s checkpoints (:func:`read_fqe`) logged into its scored
    run (:func:`scored_run`) as ``fqe_estimate`` at the checkpoints' steps, with the tag
    :data:`FQE_TAG`; a run with the same settings logged is skipped. Returns the run id."""
    check_config(pf, c, plain)
    fqe = read_fqe(pf)
    client, found = scored_run_of(pf, c, plain)
    run_id, settings = found.info.run_id, json.dumps(fqe["settings"], sort_keys=True)
    if found.data.tags.get(FQE_TAG) == settings:
        say(f"{pf.folder}: FQE estimates already logged (MLflow run {run_id}), skipped")
        return run_id
    for step, value in sorted(fqe["estimates"].items()):
        client.log_metric(run_id, FQE_METRIC, value, step=step)
    client.set_tag(run_id, FQE_TAG, settings)
    say(
        f"{pf.manifest['mode']} seed {pf.manifest['seed']}: FQE estimates of "
        f"{len(fqe['estimates'])} checkpoints logged (MLflow run {run_id})"
    )
    return run_id
