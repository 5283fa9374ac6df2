"""The peers: d3rlpy's discrete algorithms on exactly the transitions of a qmax run, scored by
our evaluator and logged beside the qmax runs (make peers creates their environment first).

python src/peers.py export --out peers/random0                     # the default run's data
python src/peers.py export dataset.seed=1 env=acrobot --out peers/acrobot1
python src/peers.py train peers/random0 --algorithm dqn --seed 0 1 2   # in .venv-peers
python src/peers.py score peers/random0                            # every policy folder there
python src/peers.py score peers/random0/policies/dqn_seed0 eval.episodes=100
python src/peers.py judge peers/random0 dynamics=learned           # offline: qmax's metric
python src/peers.py fqe peers/random0                              # offline: d3rlpy's FQE

export: the Hydra overrides compose a qmax config (as src/main.py does); its transitions, obtained
as a run of that config obtains them (any dataset source), go to OUT/transitions.npz with their
episode starts, and their identity to OUT/dataset.json.
train: runs src/d3rlpy_peers.py train in .venv-peers (its options pass through: --algorithm,
--seed, --n-steps, --checkpoint-every, --param KEY=VALUE, --threads); policy folders go to
OUT/policies/<algorithm>_seed<k>/.
score: every checkpoint's greedy policy on our evaluator (the start states, steps and success
criterion of the config: the export's overrides plus the ones given here, which may change eval.*
and tracking.*, not the data), one MLflow run per policy folder in the qmax runs' experiment
(tag mode=d3rlpy-<algorithm>, step = gradient steps). A folder already scored with the same
evaluation is skipped, and so is (with a note) an export's folder whose training has not
finished. Then src/analyze.py lists the peers beside the qmax runs on the same data.
judge: every checkpoint of the scored folders scored offline, as qmax scores its iterations:
policy_value (Eq. 4 from every logged s_tp1 on the learned model that a qmax run of the config
fits: pass dynamics=learned and the qmax runs' dynamics.* and rollout.*) and model_survival,
logged into each folder's scored run at the checkpoints' steps; the analysis then reports the
checkpoint that qmax's model picks beside the final one and the best in hindsight.
fqe: d3rlpy's own offline judge, fitted Q evaluation (DiscreteFQE with FQEConfig's defaults,
--n-steps gradient steps per checkpoint), of every checkpoint of the scored folders, in
.venv-peers (src/d3rlpy_peers.py fqe: fqe.json in each folder; an estimate already made with the
same settings is kept), then logged into each folder's scored run as fqe_estimate; the analysis
reports the checkpoint FQE picks beside qmax's pick.
Exit status 2 with a message when the config, the data, a policy folder or the store is unusable.
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax.choices import PROJECT_ROOT  # noqa: E402

PEERS_PYTHON = PROJECT_ROOT / ".venv-peers" / "bin" / "python"  # make peers creates it
PEERS_SCRIPT = PROJECT_ROOT / "src" / "d3rlpy_peers.py"


def compose(overrides: list[str]):
    """``conf/config.yaml`` composed with ``overrides``, the schema and resolver registered as
    ``src/main.py`` registers them."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from qmax.experiment.config import QmaxConfig

    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))
    with initialize_config_dir(config_dir=str(PROJECT_ROOT / "conf"), version_base="1.3"):
        return hydra_compose(config_name="config", overrides=list(overrides))


def typed_config(overrides: list[str]):
    """``(typed config, resolved plain dict)`` of ``overrides``, validated."""
    from qmax.experiment.config import as_plain, typed

    cfg = compose(overrides)
    return typed(cfg), as_plain(cfg)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python src/peers.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    e = sub.add_parser("export", help="write a config's transitions for the peers")
    e.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="Hydra overrides")
    e.add_argument("--out", type=Path, required=True, metavar="DIR", help="the export folder")
    t = sub.add_parser(
        "train", help="train peers in .venv-peers (src/d3rlpy_peers.py train; options pass on)"
    )
    t.add_argument("export_dir", type=Path, metavar="DIR")

    def on_folders(name: str, help: str, overrides: str) -> argparse.ArgumentParser:
        """A command on an export's policy folders (or one of them) and Hydra overrides."""
        c = sub.add_parser(name, help=help)
        c.add_argument(
            "path", type=Path, metavar="PATH", help="an export folder or a policy folder"
        )
        c.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help=overrides)
        return c

    on_folders(
        "score", "score policy folders with our evaluator, log to MLflow",
        "Hydra overrides on top of the export's (eval.*, tracking.*, threads)",
    )  # fmt: skip
    on_folders(
        "judge",
        "score scored policy folders offline: policy_value and model_survival on the learned "
        "model of their data, logged into their runs",
        "Hydra overrides on top of the export's: dynamics=learned and the qmax runs' model "
        "settings (dynamics.*, rollout.*), and the scoring's eval.* and tracking.*",
    )
    f = on_folders(
        "fqe",
        "d3rlpy's fitted Q evaluation of scored policy folders (in .venv-peers), logged into "
        "their runs",
        "Hydra overrides on top of the export's: the scoring's eval.* and tracking.*",
    )
    f.add_argument("--n-steps", type=int, default=None, help="FQE's gradient steps per checkpoint")
    f.add_argument("--seed", type=int, default=None, help="d3rlpy.seed before each fit")
    f.add_argument("--threads", type=int, default=None, help="torch threads of FQE")
    return p


def _missing_peers_env() -> bool:
    if PEERS_PYTHON.is_file():
        return False
    print(
        f"peers: error: {PEERS_PYTHON} is missing: run `make peers` (d3rlpy's own "
        "environment) first",
        file=sys.stderr,
    )
    return True


def _in_peers_env(*args: str) -> int:
    """``src/d3rlpy_peers.py ARGS`` in .venv-peers; its exit status."""
    cmd = [str(PEERS_PYTHON), str(PEERS_SCRIPT), *args]
    return subprocess.run(cmd, env={**os.environ, "PYTHONNOUSERSITE": "1"}).returncode


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args, rest = parser().parse_known_args(argv)
    if args.command != "train" and rest:
        parser().error(f"unrecognized arguments: {' '.join(rest)}")
    if args.command == "train":
        if _missing_peers_env():
            return 2
        return _in_peers_env("train", str(args.export_dir), *rest)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from qmax.data.user_data import DatasetError
    from qmax.experiment.config import ConfigError
    from qmax.experiment.tracking import TrackingError
    from qmax.interop import peers

    try:
        if args.command == "export":
            c, plain = typed_config(args.overrides)
            ident = peers.export(c, plain, args.overrides, args.out)
            print(
                f"export: {args.out.resolve()} ({ident['transitions']} transitions, "
                f"{ident['episodes']} episodes, {ident['terminal_transitions']} terminal; "
                f"env {ident['env']['name']}, dataset {ident['tags']['dataset']})"
            )
            return 0
        for folder in peers.policy_folders(args.path):
            try:
                pf = peers.read_policy_folder(folder)
            except peers.UnfinishedTraining as err:
                if folder == args.path:
                    raise  # the policy folder was named itself: an error
                print(f"skipped: {err}")  # an export's training still running, or stopped early
                continue
            overrides = [*pf.identity.get("overrides", []), *args.overrides]
            c, plain = typed_config(overrides)
            if args.command == "judge":
                peers.judge(pf, c, plain, say=print)
                continue
            if args.command == "fqe":
                peers.scored_run_of(pf, c, plain)  # scored, or an error before the hours of FQE
                options = [
                    f"--{k.replace('_', '-')}={v}"
                    for k, v in (("n_steps", args.n_steps), ("seed", args.seed),
                                 ("threads", args.threads))
                    if v is not None
                ]  # fmt: skip
                if _missing_peers_env():
                    return 2
                rc = _in_peers_env("fqe", str(pf.folder), *options)
                if rc != 0:
                    return rc
                peers.log_fqe(pf, c, plain, say=print)
                continue
            done = peers.score(pf, c, plain, args.overrides, say=print)
            if not done.skipped:
                best = max(done.results.items(), key=lambda kv: (kv[1].success_rate, -kv[0]))
                last = max(done.results)
                print(
                    f"{pf.manifest['mode']} seed {pf.manifest['seed']}: final checkpoint (step "
                    f"{last}) success {done.results[last].success_rate:.3f}; best in hindsight "
                    f"(step {best[0]}, an upper bound) {best[1].success_rate:.3f}"
                )
    except (
        peers.PeerError, ConfigError, DatasetError, TrackingError, HydraException,
        OmegaConfBaseException,
    ) as err:  # fmt: skip
        print(f"peers: error: {str(err).strip()}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
