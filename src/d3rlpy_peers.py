"""The peers' side: d3rlpy's algorithms trained on the transitions a qmax run uses (its
discrete ones; on a continuous action's export, its continuous ones: CQL, IQL, TD3+BC, BCQ, BC).

Runs in its own environment, .venv-peers (``make peers``: d3rlpy 2.8.1 pins gymnasium 1.0, which
cannot live beside the project's Gymnasium); it imports d3rlpy, numpy and torch, never qmax.

.venv-peers/bin/python src/d3rlpy_peers.py train EXPORT_DIR --algorithm dqn --seed 0
.venv-peers/bin/python src/d3rlpy_peers.py train EXPORT_DIR --algorithm discrete_cql --seed 0 \\
    --n-steps 30000 --checkpoint-every 3000 --param alpha=4.0
.venv-peers/bin/python src/d3rlpy_peers.py train EXPORT_DIR --algorithm dqn --seed 0 \
    --param learning_rate=0.001 --param target_update_interval=100 --variant lr1e3_tu100
.venv-peers/bin/python src/d3rlpy_peers.py check EXPORT_DIR     # the conversion's counts
.venv-peers/bin/python src/d3rlpy_peers.py fqe EXPORT_DIR/policies/dqn_seed0   # d3rlpy's FQE

EXPORT_DIR is what ``python src/peers.py export`` wrote: ``transitions.npz`` (``s_t (N, d)``,
``a_t (N,)``, ``r_t (N,)``, ``s_tp1 (N, d)``, ``terminal_t (N,)``, ``episode_start (N,)``) and
``dataset.json`` (the dataset's identity). Training writes, per algorithm and seed, a policy
folder ``EXPORT_DIR/policies/<algorithm>_seed<k>/`` (``<algorithm>-<variant>_seed<k>/`` with
``--variant``, whose runs are tagged ``mode`` ``d3rlpy-<algorithm>-<variant>``, a series of
their own): ``policy_step_NNNNNN.pt`` at every
checkpoint (d3rlpy's ``save_policy``: a traced TorchScript function of the greedy policy,
states ``(B, d)`` float32 -> actions ``(B,)`` int64) and ``manifest.json`` (algorithm, d3rlpy's
full config, seed, budget, the dataset's identity, the conversion's counts, the checkpoints with
their training seconds). ``python src/peers.py score`` scores them with qmax's evaluator.

``fqe POLICY_DIR...`` is d3rlpy's own answer to choosing a checkpoint offline: fitted Q evaluation
(``d3rlpy.ope.DiscreteFQE`` with ``FQEConfig``'s defaults, :func:`fqe`) of every checkpoint's
policy on the same transitions, its estimate the mean ``Q_FQE(s_0, pi(s_0))`` over the data's
episode starts (d3rlpy's ``InitialStateValueEstimationEvaluator``), written to ``fqe.json`` in the
policy folder; ``python src/peers.py fqe`` logs it beside the scoring.

The conversion (:func:`to_arrays`) keeps every one of our transitions, and only ours:

* d3rlpy 2.8.1's ``MDPDataset(observations, actions, rewards, terminals, timeouts)`` cuts an
  episode after each row flagged ``terminals`` or ``timeouts`` (rows after the last flag are
  dropped) and has no next-state array: a transition's next observation is the next row's
  observation, except after a terminal row, whose next observation is zeros (its target is
  ``r`` anyway). An episode has ``T`` transitions when it ended terminal and ``T - 1`` when it
  timed out (``Episode.transition_count``); minibatches sample those transitions uniformly.
* So an episode of ours that ends terminal becomes ``T`` rows, ``terminals`` on the last; one
  that ends otherwise (Gymnasium's time limit, or the data's end) becomes ``T + 1`` rows: its
  ``T`` states, then the last transition's ``s_tp1`` with action 0 and reward 0 (never a
  transition's own action or reward; a picker's ``next_action``, which these algorithms do not
  use), ``timeouts`` on that extra row.
* A d3rlpy episode starts at each of our episode starts (``episode_start``), after every terminal
  transition, and wherever ``s_t`` is not the previous row's ``s_tp1`` (a user's file may flag
  an episode whose states jump; d3rlpy would otherwise take the wrong next state). Collected
  data has no such jumps, so its episodes are ours one for one; :func:`conversion_counts` says.

Observations are the dataset's states as float32 (the internal state, as qmax's networks see it,
e.g. Acrobot's angles, not its cos/sin observation); actions int; rewards float32.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MANIFEST_FORMAT = 1
EXPORT_FORMAT = 1  # the format of transitions.npz + dataset.json (qmax.interop.peers.EXPORT_FORMAT)
ARRAYS = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t", "episode_start")
# The training budget of a peer: gradient steps, and a checkpoint (a saved policy) every so many.
# 30k steps took 220-460 s per algorithm on one core here; 10 checkpoints give the curve.
N_STEPS = 30_000
CHECKPOINT_EVERY = 3_000
# --algorithm name -> (d3rlpy config class name, MLflow mode tag). Their hyperparameters are
# d3rlpy's defaults unless --param sets one (recorded in the manifest either way).
ALGORITHMS = {
    "nfq": ("NFQConfig", "d3rlpy-nfq"),
    "dqn": ("DQNConfig", "d3rlpy-dqn"),
    "double_dqn": ("DoubleDQNConfig", "d3rlpy-double-dqn"),
    "discrete_cql": ("DiscreteCQLConfig", "d3rlpy-discrete-cql"),
    "discrete_bcq": ("DiscreteBCQConfig", "d3rlpy-discrete-bcq"),
    "discrete_sac": ("DiscreteSACConfig", "d3rlpy-discrete-sac"),
    "discrete_bc": ("DiscreteBCConfig", "d3rlpy-discrete-bc"),
}
DEFAULT_ALGORITHMS = ("dqn", "double_dqn", "discrete_cql", "discrete_bcq", "discrete_bc")
# A continuous action's export (its dataset.json's env.action_values: qmax ran the action over
# those candidates, a_t their index): d3rlpy's continuous algorithms on the box actions
# action_values[a_t], with d3rlpy's defaults and a MinMaxActionScaler to the box (their
# policies act in [-1, 1]; the saved policy maps back, so it emits box actions (B, 1) float32).
CONTINUOUS_ALGORITHMS = {
    "cql": ("CQLConfig", "d3rlpy-cql"),
    "iql": ("IQLConfig", "d3rlpy-iql"),
    "td3_plus_bc": ("TD3PlusBCConfig", "d3rlpy-td3-plus-bc"),
    "bcq": ("BCQConfig", "d3rlpy-bcq"),
    "bc": ("BCConfig", "d3rlpy-bc"),
}
DEFAULT_CONTINUOUS_ALGORITHMS = tuple(CONTINUOUS_ALGORITHMS)
POLICY_FILE = "policy_step_{:06d}.pt"
MANIFEST = "manifest.json"
# Fitted Q evaluation of a policy folder's checkpoints (d3rlpy's DiscreteFQE): its gradient steps
# per checkpoint (d3rlpy's offline policy selection tutorial fits 10,000) and its results' file
FQE_STEPS = 10_000
FQE_FILE = "fqe.json"
FQE_FORMAT = 1


class PeerDataError(ValueError):
    """The export cannot be converted: the message names the file and the problem."""


# -- the export ----------------------------------------------------------------------------------
def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_export(export_dir: Path) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays of ``transitions.npz`` and the identity of ``dataset.json``, checked: the
    format, the npz's checksum, every array present with matching lengths."""
    export_dir = Path(export_dir)
    meta_path, npz = export_dir / "dataset.json", export_dir / "transitions.npz"
    for p in (meta_path, npz):
        if not p.is_file():
            raise PeerDataError(
                f"{p}: missing; export a dataset first (python src/peers.py export ... --out "
                f"{export_dir})"
            )
    try:
        identity = json.loads(meta_path.read_text())
    except ValueError as err:
        raise PeerDataError(f"{meta_path}: not JSON ({err})") from None
    if identity.get("format") != EXPORT_FORMAT:
        raise PeerDataError(
            f"{meta_path}: format {identity.get('format')!r}, this code reads {EXPORT_FORMAT}"
        )
    if sha256_file(npz) != identity.get("npz_sha256"):
        raise PeerDataError(f"{npz}: its SHA-256 is not the one {meta_path} records")
    with np.load(npz, allow_pickle=False) as f:
        missing = [k for k in ARRAYS if k not in f.files]
        if missing:
            raise PeerDataError(f"{npz}: no array {', '.join(missing)}")
        arrays = {k: np.array(f[k]) for k in ARRAYS}
    n = len(arrays["a_t"])
    bad = [k for k, v in arrays.items() if len(v) != n]
    if bad or n == 0:
        raise PeerDataError(f"{npz}: arrays {bad or list(ARRAYS)} do not have {n} > 0 rows")
    return arrays, identity


# -- the conversion (numpy only) -------------------------------------------------------------------
def segments(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(starts, ends)``: the row ranges ``[start, end)`` of d3rlpy's episodes (see the module
    docstring: our episode starts, after terminal rows, and where ``s_t`` jumps)."""
    n = len(arrays["a_t"])
    cut = np.asarray(arrays["episode_start"], dtype=bool).copy()
    cut[0] = True
    if n > 1:
        cut[1:] |= np.asarray(arrays["terminal_t"][:-1], dtype=bool)
        cut[1:] |= ~(arrays["s_t"][1:] == arrays["s_tp1"][:-1]).all(axis=1)
    starts = np.flatnonzero(cut)
    return starts, np.append(starts[1:], n)


def to_arrays(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The ``MDPDataset`` arrays of our transitions: ``observations (M, d)`` float32, ``actions
    (M,)`` int64, ``rewards (M,)`` float32, ``terminals (M,)`` and ``timeouts (M,)`` float32, with
    ``M = N +`` the number of episodes that do not end terminal (their extra last row)."""
    s_t, s_tp1 = arrays["s_t"], arrays["s_tp1"]
    a_t, r_t = arrays["a_t"].astype(np.int64), arrays["r_t"]
    terminal = np.asarray(arrays["terminal_t"], dtype=bool)
    obs, act, rew, term, tout = [], [], [], [], []
    for i, j in zip(*segments(arrays), strict=True):
        T = j - i
        flags = np.zeros(T, dtype=np.float32)
        obs.append(s_t[i:j])
        act.append(a_t[i:j])
        rew.append(r_t[i:j])
        if terminal[j - 1]:
            flags[-1] = 1.0
            term.append(flags)
            tout.append(np.zeros(T, dtype=np.float32))
        else:  # the extra row: the last transition's next state, so that it is kept
            obs.append(s_tp1[j - 1 : j])
            act.append(np.zeros(1, dtype=np.int64))
            rew.append(np.zeros(1))
            term.append(np.zeros(T + 1, dtype=np.float32))
            tout.append(np.append(np.zeros(T, dtype=np.float32), np.float32(1.0)))
    return {
        "observations": np.concatenate(obs).astype(np.float32),
        "actions": np.concatenate(act),
        "rewards": np.concatenate(rew).astype(np.float32),
        "terminals": np.concatenate(term),
        "timeouts": np.concatenate(tout),
    }


def conversion_counts(arrays: dict[str, np.ndarray]) -> dict[str, int]:
    """What the conversion did, in counts (recorded in the manifest)."""
    starts, ends = segments(arrays)
    terminal = np.asarray(arrays["terminal_t"], dtype=bool)
    ours = np.asarray(arrays["episode_start"], dtype=bool).copy()
    ours[0] = True
    ended_terminal = int(terminal[ends - 1].sum())
    return {
        "transitions": int(len(terminal)),
        "episodes": int(ours.sum()),  # ours (qmax.data.episode_starts)
        "d3rlpy_episodes": int(len(starts)),
        "terminated_episodes": ended_terminal,
        "timeout_episodes": int(len(starts)) - ended_terminal,  # each with its extra row
        "extra_splits": int(len(starts)) - int(ours.sum()),  # states that jump inside an episode
        "rows": int(len(terminal)) + int(len(starts)) - ended_terminal,
    }


def action_values(identity: dict) -> np.ndarray | None:
    """A continuous action's candidates (the export's ``env.action_values``), else None."""
    values = identity.get("env", {}).get("action_values")
    return None if not values else np.asarray(values, dtype=np.float64)


def to_mdp_dataset(arrays: dict[str, np.ndarray], n_actions: int, values: np.ndarray | None = None):
    """A d3rlpy ``MDPDataset`` of our transitions (discrete, ``n_actions`` actions; with
    ``values``, the continuous box actions ``values[a_t]`` (M, 1) float32), checked to hold
    exactly ``N`` transitions."""
    from d3rlpy import ActionSpace
    from d3rlpy.dataset import MDPDataset

    a = to_arrays(arrays)
    if values is None:
        space, size, actions = ActionSpace.DISCRETE, n_actions, a["actions"]
    else:  # an extra row's action 0 becomes values[0]: never a transition's (see to_arrays)
        space, size = ActionSpace.CONTINUOUS, 1
        actions = values[a["actions"]].astype(np.float32)[:, None]
    dataset = MDPDataset(
        observations=a["observations"], actions=actions, rewards=a["rewards"],
        terminals=a["terminals"], timeouts=a["timeouts"], action_space=space, action_size=size,
    )  # fmt: skip
    n = len(arrays["a_t"])
    if dataset.transition_count != n:  # a broken invariant of the conversion, not a user error
        raise AssertionError(f"MDPDataset holds {dataset.transition_count} transitions, not {n}")
    return dataset


# -- training ---------------------------------------------------------------------------------------
def parse_params(items: list[str]) -> dict:
    """``["alpha=4.0", "target_update_interval=1000"]`` -> ``{"alpha": 4.0, ...}`` (values as
    JSON where they parse, else strings)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise PeerDataError(f"--param {item!r} is not KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def algorithm_config(algorithm: str, params: dict, values: np.ndarray | None = None):
    """d3rlpy's config of ``algorithm``: its defaults, ``params`` replacing some. ``values``: a
    continuous action's candidates, which need a continuous algorithm (its action scaler the
    box ``[values[0], values[-1]]`` unless ``params`` set one)."""
    import d3rlpy

    table = ALGORITHMS if values is None else CONTINUOUS_ALGORITHMS
    known = {**ALGORITHMS, **CONTINUOUS_ALGORITHMS}
    if algorithm not in known:
        raise PeerDataError(f"unknown algorithm {algorithm!r}: one of {sorted(known)}")
    if algorithm not in table:
        kind = "a discrete" if values is None else "a continuous action's"
        raise PeerDataError(
            f"algorithm {algorithm!r} does not train on {kind} export: one of {sorted(table)}"
        )
    cls = getattr(d3rlpy.algos, table[algorithm][0])
    params = dict(params)
    if values is not None and "action_scaler" not in params:
        params["action_scaler"] = d3rlpy.preprocessing.MinMaxActionScaler(
            minimum=np.array([values[0]]), maximum=np.array([values[-1]])
        )
    try:
        return cls(**params)
    except TypeError as err:
        raise PeerDataError(f"--param for {algorithm}: {err}") from None


def _write_json(path: Path, obj: dict) -> None:
    """``obj`` as JSON at ``path``, via a temporary file (never half a manifest)."""
    with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as fh:
        json.dump(obj, fh, indent=2, sort_keys=True)
        fh.write("\n")
    os.chmod(fh.name, 0o644)
    os.replace(fh.name, path)


VARIANT_NAME = re.compile(r"[a-z0-9][a-z0-9_]*")  # --variant: a settings' name in folders and tags


def check_variant(variant: str | None) -> None:
    if variant is not None and not VARIANT_NAME.fullmatch(variant):
        raise PeerDataError(
            f"--variant {variant!r}: use lowercase letters, digits and _ (e.g. lr1e3_tu100)"
        )


def policy_dir(export_dir: Path, algorithm: str, seed: int, variant: str | None = None) -> Path:
    """``policies/<algorithm>_seed<k>``, or ``<algorithm>-<variant>_seed<k>`` for a variant."""
    name = algorithm if variant is None else f"{algorithm}-{variant}"
    return Path(export_dir) / "policies" / f"{name}_seed{seed}"


def mode_tag(algorithm: str, variant: str | None = None) -> str:
    """The MLflow ``mode`` tag of the peer's runs: e.g. ``d3rlpy-dqn``, ``d3rlpy-dqn-lr1e3_tu100``
    (a variant is its own series in the analysis)."""
    base = {**ALGORITHMS, **CONTINUOUS_ALGORITHMS}[algorithm][1]
    return base if variant is None else f"{base}-{variant}"


def train(
    export_dir: Path,
    algorithm: str,
    seed: int,
    *,
    n_steps: int = N_STEPS,
    checkpoint_every: int = CHECKPOINT_EVERY,
    params: dict | None = None,
    variant: str | None = None,
    out: Path | None = None,
    threads: int = 1,
    log=print,
) -> Path:
    """Train ``algorithm`` (seeded with ``seed``: ``d3rlpy.seed``) for ``n_steps`` gradient steps
    on the export's transitions, saving the greedy policy every ``checkpoint_every`` steps into
    the policy folder ``out`` (default :func:`policy_dir`); returns that folder. ``variant`` names
    a choice of ``params`` (its folder and its ``mode`` tag, :func:`mode_tag`, are its own)."""
    import d3rlpy
    import torch
    from d3rlpy.logging import NoopAdapterFactory

    if n_steps <= 0 or checkpoint_every <= 0 or n_steps % checkpoint_every:
        raise PeerDataError(
            f"--n-steps {n_steps} must be a positive multiple of --checkpoint-every "
            f"{checkpoint_every}"
        )
    check_variant(variant)
    params = dict(params or {})
    arrays, identity = read_export(export_dir)
    values = action_values(identity)
    config = algorithm_config(algorithm, params, values)
    out = Path(out) if out is not None else policy_dir(export_dir, algorithm, seed, variant)
    out.mkdir(parents=True, exist_ok=True)
    # a retrain replaces the folder: no manifest until its first checkpoint, no old policies
    (out / MANIFEST).unlink(missing_ok=True)
    for old in out.glob("policy_step_*.pt"):
        old.unlink()
    torch.set_num_threads(threads)
    d3rlpy.seed(seed)
    dataset = to_mdp_dataset(arrays, int(identity["env"]["n_actions"]), values)
    algo = config.create(device=False)
    manifest = {
        "format": MANIFEST_FORMAT,
        "library": "d3rlpy",
        "d3rlpy_version": d3rlpy.__version__,
        "torch_version": torch.__version__,
        "algorithm": algorithm,
        "algorithm_class": type(algo).__name__,
        "mode": mode_tag(algorithm, variant),
        "variant": variant,
        "seed": seed,
        "n_steps": n_steps,
        "checkpoint_every": checkpoint_every,
        "threads": threads,
        "params": params,  # what --param changed; the rest are d3rlpy's defaults
        "config": json.loads(config.serialize()),  # d3rlpy's full config, defaults included
        "dataset": identity,
        "conversion": conversion_counts(arrays),
        "policy": {
            "input": f"states (B, {identity['env']['state_dim']}) float32, as s_t of the export",
            "output": "greedy actions (B,) int64 (d3rlpy save_policy, TorchScript)"
            if values is None
            else f"box actions (B, 1) float32 in [{values[0]}, {values[-1]}] (d3rlpy "
            "save_policy, TorchScript)",
        },
        "checkpoints": [],
        "finished": False,
    }
    log(
        f"{algorithm} seed {seed}: {n_steps} steps on {manifest['conversion']['transitions']} "
        f"transitions ({manifest['conversion']['d3rlpy_episodes']} episodes) -> {out}"
    )
    t0 = time.perf_counter()
    fitter = algo.fitter(
        dataset, n_steps=n_steps, n_steps_per_epoch=checkpoint_every,
        logger_adapter=NoopAdapterFactory(), show_progress=False, with_timestamp=False,
        experiment_name=out.name,
    )  # fmt: skip
    for epoch, metrics in fitter:
        train_s = time.perf_counter() - t0  # saving the policy below is not training
        step = epoch * checkpoint_every
        name = POLICY_FILE.format(step)
        algo.save_policy(str(out / name))
        manifest["checkpoints"].append(
            {"step": step, "file": name, "train_seconds": round(train_s, 3),
             "losses": {k: float(v) for k, v in metrics.items()}}
        )  # fmt: skip
        _write_json(out / MANIFEST, manifest)
        log(
            f"  step {step}: {train_s:.1f} s, "
            + ", ".join(f"{k} {v:.4g}" for k, v in metrics.items())
        )
        t0 += time.perf_counter() - t0 - train_s  # the clock without the save
    manifest["finished"] = True
    manifest["train_seconds"] = manifest["checkpoints"][-1]["train_seconds"]
    _write_json(out / MANIFEST, manifest)
    return out


# -- fitted Q evaluation ----------------------------------------------------------------------------
class _SavedPolicy:
    """What ``DiscreteFQE`` asks of the algorithm it evaluates, from a saved policy (a
    checkpoint's TorchScript, states (B, d) float32 -> actions (B,) int64): its ``impl``'s
    ``predict_best_action`` on a batch of next states (the FQE target's action) and ``predict``
    on an array."""

    def __init__(self, module):
        self.module = module
        self.impl = self

    def predict_best_action(self, x):
        return self.module(x.float()).long()

    def predict(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.module(torch.as_tensor(np.asarray(x, np.float32))).numpy()


def fqe_settings(n_steps: int, seed: int) -> dict:
    """What an FQE estimate depends on besides the policy and the data (``fqe.json``'s
    ``settings``; a folder estimated with other settings is estimated again)."""
    from d3rlpy.ope import FQEConfig

    return {
        "format": FQE_FORMAT, "n_steps": n_steps, "seed": seed,
        "config": json.loads(FQEConfig().serialize()),  # d3rlpy's defaults, all of them
        "estimate": "mean Q_FQE(s_0, pi(s_0)) over the data's episode starts",
    }  # fmt: skip


def fqe(
    folder: Path, *, n_steps: int = FQE_STEPS, seed: int = 0, threads: int = 1, log=print
) -> Path:
    """Fitted Q evaluation (``d3rlpy.ope.DiscreteFQE``, ``FQEConfig``'s defaults, ``n_steps``
    gradient steps, ``d3rlpy.seed(seed)`` before each) of every checkpoint of a finished policy
    folder, on the transitions it was trained on; each estimate is ``mean_i Q_FQE(s_0^i,
    pi(s_0^i))`` over the data's episode starts ``s_0^i``. Written to ``folder/fqe.json`` after
    each checkpoint (``settings``, ``checkpoints``: step, file, estimate, seconds); a checkpoint
    already estimated with the same settings is kept, so an interrupted run goes on. Returns the
    file's path."""
    import d3rlpy
    import torch
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.ope import DiscreteFQE, FQEConfig

    folder = Path(folder)
    manifest_path = folder / MANIFEST
    if not manifest_path.is_file():
        raise PeerDataError(f"{folder}: no {MANIFEST} (not a policy folder of `train`)")
    manifest = json.loads(manifest_path.read_text())
    if not manifest.get("finished"):
        raise PeerDataError(f"{folder}: its training has not finished ({MANIFEST}: finished false)")
    if n_steps <= 0:
        raise PeerDataError(f"--n-steps must be positive, got {n_steps}")
    export_dir = folder.parent.parent  # EXPORT_DIR/policies/<name>
    arrays, identity = read_export(export_dir)
    if identity != manifest["dataset"]:
        raise PeerDataError(
            f"{folder}: trained on other data than {export_dir / 'dataset.json'} describes"
        )
    if action_values(identity) is not None:
        raise PeerDataError(
            f"{folder}: a continuous action's peer; fqe estimates discrete peers only (DiscreteFQE)"
        )
    settings = fqe_settings(n_steps, seed)
    out = folder / FQE_FILE
    done = {}
    if out.is_file():
        old = json.loads(out.read_text())
        if old.get("settings") == settings:
            done = {c["step"]: c for c in old.get("checkpoints", [])}
    torch.set_num_threads(threads)
    dataset = to_mdp_dataset(arrays, int(identity["env"]["n_actions"]))
    starts = np.asarray(arrays["s_t"][np.asarray(arrays["episode_start"], bool)], np.float32)
    result = {"settings": settings, "checkpoints": []}
    for cp in manifest["checkpoints"]:
        if cp["step"] in done:
            result["checkpoints"].append(done[cp["step"]])
            continue
        module = torch.jit.load(str(folder / cp["file"]), map_location="cpu")
        policy = _SavedPolicy(module)
        d3rlpy.seed(seed)
        t0 = time.perf_counter()
        estimator = DiscreteFQE(algo=policy, config=FQEConfig(), device=False)
        estimator.fit(
            dataset, n_steps=n_steps, n_steps_per_epoch=n_steps,
            logger_adapter=NoopAdapterFactory(), show_progress=False, with_timestamp=False,
            experiment_name=f"fqe_{folder.name}",
        )  # fmt: skip
        value = float(np.mean(estimator.predict_value(starts, policy.predict(starts))))
        seconds = time.perf_counter() - t0
        result["checkpoints"].append(
            {"step": cp["step"], "file": cp["file"], "estimate": value,
             "seconds": round(seconds, 3)}
        )  # fmt: skip
        _write_json(out, result)
        log(f"{folder.name} step {cp['step']}: FQE estimate {value:.4g} ({seconds:.1f} s)")
    return out


# -- command line ---------------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="src/d3rlpy_peers.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train peers on an export, saving policy checkpoints")
    t.add_argument("export_dir", type=Path, metavar="EXPORT_DIR")
    t.add_argument(
        "--algorithm", action="append", choices=sorted({**ALGORITHMS, **CONTINUOUS_ALGORITHMS}),
        default=None,
        help=f"repeatable (default: {' '.join(DEFAULT_ALGORITHMS)}; on a continuous action's "
        f"export {' '.join(DEFAULT_CONTINUOUS_ALGORITHMS)})",
    )  # fmt: skip
    t.add_argument("--seed", type=int, nargs="+", default=[0], help="one run per seed (default 0)")
    t.add_argument("--n-steps", type=int, default=N_STEPS, help=f"gradient steps ({N_STEPS})")
    t.add_argument(
        "--checkpoint-every", type=int, default=CHECKPOINT_EVERY,
        help=f"save the greedy policy every this many steps ({CHECKPOINT_EVERY})",
    )  # fmt: skip
    t.add_argument(
        "--param", action="append", default=[], metavar="KEY=VALUE",
        help="a d3rlpy config field instead of its default (JSON value), e.g. alpha=4.0",
    )  # fmt: skip
    t.add_argument(
        "--variant", default=None, metavar="NAME",
        help="a name for these --param settings: its own policy folder and mode tag",
    )  # fmt: skip
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    c = sub.add_parser("check", help="print the conversion's counts of an export")
    c.add_argument("export_dir", type=Path, metavar="EXPORT_DIR")
    f = sub.add_parser("fqe", help="d3rlpy's fitted Q evaluation of a policy folder's checkpoints")
    f.add_argument("folders", type=Path, nargs="+", metavar="POLICY_DIR")
    f.add_argument("--n-steps", type=int, default=FQE_STEPS, help=f"per checkpoint ({FQE_STEPS})")
    f.add_argument("--seed", type=int, default=0, help="d3rlpy.seed before each fit (default 0)")
    f.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.command == "check":
            arrays, identity = read_export(args.export_dir)
            to_mdp_dataset(arrays, int(identity["env"]["n_actions"]), action_values(identity))
            print(json.dumps(conversion_counts(arrays), indent=2))
            return 0
        if args.command == "fqe":
            for folder in args.folders:
                out = fqe(folder, n_steps=args.n_steps, seed=args.seed, threads=args.threads)
                print(f"fqe: {out}")
            return 0
        params = parse_params(args.param)
        continuous = action_values(read_export(args.export_dir)[1]) is not None
        defaults = DEFAULT_CONTINUOUS_ALGORITHMS if continuous else DEFAULT_ALGORITHMS
        for algorithm in args.algorithm or defaults:
            for seed in args.seed:
                out = train(
                    args.export_dir, algorithm, seed, n_steps=args.n_steps,
                    checkpoint_every=args.checkpoint_every, params=params, variant=args.variant,
                    threads=args.threads,
                )  # fmt: skip
                print(f"policies: {out}")
    except PeerDataError as err:
        print(f"d3rlpy_peers: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
