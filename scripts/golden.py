"""The golden battery: smoke runs of every numerics path, fingerprinted, to show that a change of
the code moved no number (only, where it must, the run key).

``record`` runs each variant below as its own ``src/main.py`` process of the checkout ``--root``
(its own dataset and model cache, its own MLflow store under ``--out``) and writes one JSON: per
variant, every logged metric at every step (wall times left out), the SHA-256 of every tensor of
every checkpoint, resume state and probe array, and the dataset tags. Wall times (the metrics
``time_*`` and ``model_fit_s``, the resume state's ``*_seconds``) are left out: they differ
between equal runs. ``compare`` says, variant by
variant, what differs between two such files.

    python scripts/golden.py record --root . --out ../golden-new            # this checkout
    git worktree add ../qmax-base <commit>
    python scripts/golden.py record --root ../qmax-base --out ../golden-old  # the same python
    python scripts/golden.py compare ../golden-old/golden.json ../golden-new/golden.json
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import io
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# name -> overrides on top of experiment=smoke (every mode, target rule, remedy, head, backend,
# environment, rollout model and data source)
VARIANTS = {
    "baseline": ["mode=baseline"],
    "max": ["mode=max"],
    "fqi": ["mode=fqi"],
    "max_all": ["mode=max", "targets.actions=all"],
    "baseline_all": ["mode=baseline", "targets.actions=all"],
    "max_best_policy": ["mode=max", "targets.max=best_policy"],
    "max_window": ["mode=max", "targets.max=window", "targets.window=2"],
    "max_decayed": ["mode=max", "targets.max=decayed"],
    "fqi_remedies": ["mode=fqi", "fqi.double=true", "fqi.clip=true", "fqi.target_every=2"],
    "fqi_cql": ["mode=fqi", "fqi.cql_alpha=0.5", "fqi.running_max=true"],
    "torch_max": ["mode=max", "backend=torch"],
    "torch_fqi_double": ["mode=fqi", "backend=torch", "fqi.double=true"],
    "per_action": ["mode=max", "network.head=per_action"],
    "average": ["mode=max", "network.average=3", "network.head=per_action"],
    "normalize": ["mode=max", "network.normalize=true"],
    "tanh_two_layers": ["mode=baseline", "network.activation=tanh", "network.hidden=[16,16]"],
    "reinit": ["mode=max", "fit=reinit"],
    "distill": ["mode=max", "targets.actions=all", "policy.distill=true"],
    "acrobot": ["mode=max", "env=acrobot"],
    "mountaincar": ["mode=max", "env=mountaincar"],
    "learned_mean": ["mode=max", "dynamics=learned"],
    "learned_random_step": ["mode=max", "dynamics=learned", "dynamics.members_use=random_step"],
    "learned_random_rollout": [
        "mode=baseline", "dynamics=learned", "dynamics.members_use=random_rollout",
    ],
    "learned_min_members": ["mode=max", "dynamics=learned", "dynamics.pessimism=min_members"],
    "learned_penalty": ["mode=max", "dynamics=learned", "dynamics.pessimism=penalty"],
    "learned_rt": [
        "mode=baseline", "dynamics=learned", "dynamics.reward=learned",
        "dynamics.termination=learned",
    ],
    "learned_all_distill": [
        "mode=max", "dynamics=learned", "targets.actions=all", "policy.distill=true",
    ],
    "controller_mixed": ["mode=max", "dataset=mixed"],
    "controller_acrobot_expert": ["mode=max", "env=acrobot", "dataset=expert"],
    "file_none": [
        "mode=max", "env=none", "dataset=file", "dataset.path={file}", "dynamics=learned",
        "dynamics.reward=learned", "dynamics.termination=learned", "eval=none",
    ],
}  # fmt: skip


def user_file(path: Path) -> None:
    """A user's logged data, as the example script makes it (1,000 random-policy CartPole-v1
    steps: observations as states, Gymnasium's reward)."""
    spec = importlib.util.spec_from_file_location(
        "gymnasium_to_npz", Path(__file__).resolve().parents[1] / "examples" / "gymnasium_to_npz.py"
    )
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    np.savez(path, **example.log_episodes("CartPole-v1", 1000, 0))


def _digest(array: np.ndarray) -> str:
    a = np.ascontiguousarray(array)
    return hashlib.sha256(f"{a.dtype}{a.shape}".encode() + a.tobytes()).hexdigest()[:16]


def _wall_time(name: str) -> bool:
    return name.startswith("time_") or name == "model_fit_s" or name.endswith("_seconds")


def _tensors(obj, prefix: str = "") -> dict[str, str]:
    """Every tensor or array in a (nested) state dict, by its path: its digest (wall times
    left out)."""
    import torch

    if isinstance(obj, torch.Tensor):
        return {prefix: _digest(obj.detach().numpy())}
    if isinstance(obj, np.ndarray):
        return {prefix: _digest(obj)}
    if isinstance(obj, dict):
        out = {}
        for k in sorted(obj, key=str):
            if not _wall_time(str(k)):
                out.update(_tensors(obj[k], f"{prefix}/{k}"))
        return out
    if isinstance(obj, list | tuple):
        out = {}
        for i, v in enumerate(obj):
            out.update(_tensors(v, f"{prefix}/{i}"))
        return out
    return {prefix: repr(obj)}


def fingerprint(uri: str, experiment: str) -> dict:
    import torch
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    out = {}
    for run in client.search_runs([exp.experiment_id], max_results=1000):
        tags = run.data.tags
        rec = {
            "status": run.info.status,
            "run_key": tags.get("run_key"),
            "code_version": tags.get("code_version"),
            "tags": {k: v for k, v in sorted(tags.items()) if k.startswith("dataset_")},
            "metrics": {
                m: {str(h.step): h.value for h in client.get_metric_history(run.info.run_id, m)}
                for m in sorted(run.data.metrics)
                if not _wall_time(m)
            },
            "artifacts": {},
        }
        root = Path(run.info.artifact_uri.removeprefix("file://"))
        for path in sorted(root.rglob("*")):
            rel = str(path.relative_to(root))
            if path.suffix == ".pt":
                obj = torch.load(io.BytesIO(path.read_bytes()), weights_only=True)
                rec["artifacts"][rel] = _tensors(obj)
            elif path.suffix == ".npz":
                with np.load(path, allow_pickle=False) as f:
                    rec["artifacts"][rel] = {k: _digest(f[k]) for k in sorted(f.files)}
        out[tags["variant"]] = rec
    return out


def record(root: Path, out: Path, only: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    uri = f"sqlite:///{(out / 'mlflow.db').resolve()}"
    data_file = out / "user.npz"
    user_file(data_file)
    names = only or list(VARIANTS)
    for name in names:
        overrides = [o.format(file=data_file.resolve()) for o in VARIANTS[name]]
        cmd = [
            sys.executable, str(root / "src" / "main.py"), "experiment=smoke", *overrides,
            f"variant={name}", f"tracking.uri={uri}", "tracking.experiment=golden",
            f"dataset.cache_dir={(out / 'cache').resolve()}",
            f"hydra.run.dir={(out / 'hydra' / name).resolve()}", "hydra/launcher=basic",
        ]  # fmt: skip
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
        status = "ok" if done.returncode == 0 else f"FAILED ({done.returncode})"
        print(f"{name}: {status} in {time.perf_counter() - t0:.1f} s", flush=True)
        if done.returncode != 0:
            print(done.stderr[-3000:], file=sys.stderr)
    result = fingerprint(uri, "golden")
    (out / "golden.json").write_text(json.dumps(result, indent=1, sort_keys=True))
    print(f"{out / 'golden.json'}: {len(result)} variants")


def _without_wall_times(runs: dict) -> dict:
    """The records with no wall time (also in a file recorded before they were left out)."""
    for rec in runs.values():
        rec["metrics"] = {m: h for m, h in rec["metrics"].items() if not _wall_time(m)}
        rec["artifacts"] = {
            path: {k: v for k, v in tensors.items() if not _wall_time(k.strip("/").split("/")[0])}
            for path, tensors in rec["artifacts"].items()
        }
    return runs


def compare(old_path: Path, new_path: Path) -> int:
    old = _without_wall_times(json.loads(old_path.read_text()))
    new = _without_wall_times(json.loads(new_path.read_text()))
    differ = 0
    for name in sorted(old.keys() | new.keys()):
        if name not in old or name not in new:
            print(f"{name}: only in {'old' if name in old else 'new'}")
            differ += 1
            continue
        a, b = old[name], new[name]
        notes = []
        for part in ("status", "tags", "metrics", "artifacts"):
            if a[part] != b[part]:
                if isinstance(a[part], dict):
                    keys = sorted(
                        k
                        for k in a[part].keys() | b[part].keys()
                        if a[part].get(k) != b[part].get(k)
                    )
                    notes.append(
                        f"{part} differ: {', '.join(keys[:8])}{' ...' if len(keys) > 8 else ''}"
                    )
                else:
                    notes.append(f"{part}: {a[part]} -> {b[part]}")
        values = sum(len(h) for h in a["metrics"].values())
        tensors = sum(len(t) for t in a["artifacts"].values())
        moved = "key moved" if a["run_key"] != b["run_key"] else "same key"
        if notes:
            differ += 1
            print(f"{name}: DIFFERENT ({moved}): " + "; ".join(notes))
        else:
            print(f"{name}: identical: {values} metric values, {tensors} tensors ({moved})")
    print(
        f"{len(old.keys() & new.keys()) - differ} of {len(old.keys() | new.keys())} variants identical"
    )
    return 1 if differ else 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rec = sub.add_parser("record")
    rec.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    rec.add_argument("--out", type=Path, required=True)
    rec.add_argument("--only", nargs="*", default=[], choices=list(VARIANTS))
    cmp_ = sub.add_parser("compare")
    cmp_.add_argument("old", type=Path)
    cmp_.add_argument("new", type=Path)
    args = ap.parse_args()
    if args.cmd == "record":
        record(args.root.resolve(), args.out, args.only)
    else:
        sys.exit(compare(args.old, args.new))


if __name__ == "__main__":
    main()
