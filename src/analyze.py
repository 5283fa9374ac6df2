"""Analyse a sweep from the MLflow store: Figure 1, Figure 2, correlations, policy selection.

python src/analyze.py                          # the newest sweep in <project>/mlflow.db
python src/analyze.py --sweep /abs/multirun/2026-01-01/12-00-00 --mode baseline --mode max
python src/analyze.py --tracking-uri sqlite:////tmp/x/mlflow.db --group-by rollout.horizon

Writes a report folder (figures as PNG and PDF, CSV tables, summary.md) and logs it back to the
MLflow experiment <experiment>-analysis as an analysis run (tag qmax.analysis=true), linked both ways by tags. Lists the
peers scored on the same data (python src/peers.py) beside the runs: their final and best
checkpoint (the latter in hindsight, an upper bound) in one table with the runs' selected, final
and best iterations (comparison.csv, peers.csv, summary.md). Registers every analysed run's
selected policy in the MLflow Model Registry: one registered model per experiment,
<experiment>-controller (e.g. qmax-cartpole-controller), one version per run and selected
iteration (an MLflow pytorch model in the run's artifacts, controller/iter_NNN: observations
(B, obs_dim) float32 -> actions (B,) int64), alias "selected" on the best run of this analysis by
--select-by; re-running adds no duplicate versions. Load it with
mlflow.pytorch.load_model("models:/qmax-cartpole-controller@selected"). Exit status 2 with a
message when the selection, the store or a run's checkpoint is unusable.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax import analysis  # noqa: E402
from qmax.choices import PROJECT_ROOT  # noqa: E402
from qmax.interop import registry
from qmax.interop.export import ControllerError  # noqa: E402

TRACKING_YAML = PROJECT_ROOT / "conf" / "tracking" / "local.yaml"


def _default_experiment(env: str = "cartpole", path: Path = TRACKING_YAML) -> str:
    """The experiment name of conf/tracking/local.yaml (the value lives once, in conf/).

    The value may be a plain name (``qmax-cartpole``) or interpolate the env group's name
    (``qmax-${env.name}``): it is resolved as ``tracking.experiment`` of a config whose
    ``env.name`` is ``env``.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    cfg = OmegaConf.create({"env": {"name": env}, "tracking": OmegaConf.load(path)})
    try:
        return str(cfg.tracking.experiment)
    except OmegaConfBaseException as err:
        raise analysis.AnalysisError(
            f"cannot resolve tracking.experiment of {path} with env.name={env!r}: "
            f"{str(err).splitlines()[0]} "
            "(pass --experiment)"
        ) from err


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python src/analyze.py",
        description=__doc__,
        epilog=(
            "Files written: figure1_probe_targets.{png,pdf}, figure2_targets_success.{png,pdf}, "
            "iterations.csv (one row per run and iteration), selection.csv, "
            "selection_summary.csv, correlations.csv, convergence.csv, selection.json, "
            "summary.md. Errors (no runs, missing metric, mixed settings, unreadable store) "
            "exit with status 2."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sel = p.add_argument_group("which runs")
    sel.add_argument(
        "--tracking-uri",
        default=None,
        help="MLflow store to read (never created). Default: $MLFLOW_TRACKING_URI, else "
        f"sqlite:///{PROJECT_ROOT}/mlflow.db",
    )
    sel.add_argument(
        "--experiment", default=None, help="MLflow experiment (default: tracking.experiment of "
        "conf/tracking/local.yaml resolved with --env, e.g. qmax-cartpole)"
    )  # fmt: skip
    sel.add_argument(
        "--env", default="cartpole", metavar="NAME",
        help="env group name that the default experiment name is resolved with (a "
        "tracking.experiment of qmax-${env.name} gives qmax-NAME); selects no runs by itself. "
        "Default: cartpole",
    )  # fmt: skip
    sel.add_argument(
        "--sweep",
        action="append",
        default=None,
        help="value of the runs' `sweep` tag (the absolute Hydra sweep folder); repeat to analyse "
        "several sweeps together (each must hold runs). Default: the sweep of the most recently "
        "started run that is not an analysis run",
    )
    sel.add_argument(
        "--mode", action="append", default=None, metavar="MODE",
        help="keep runs with this mode tag (repeat for several: --mode baseline --mode max)",
    )  # fmt: skip
    sel.add_argument(
        "--dynamics", action="append", default=None, metavar="NAME",
        help="keep runs with this dynamics tag (repeatable)",
    )  # fmt: skip
    sel.add_argument(
        "--filter", action="append", default=[], metavar="KEY=VALUE",
        help="keep runs whose tag KEY equals VALUE, or param KEY with params.KEY=VALUE "
        "(e.g. --filter params.rollout.horizon=30); repeatable, a key given twice matches "
        "either value",
    )  # fmt: skip
    sel.add_argument(
        "--group-by", nargs="+", default=[], metavar="PARAM",
        help="param keys allowed to differ between the selected runs; they become extra "
        "columns of the tables and separate series of the figures. Without it, runs that differ "
        "in any param other than seed, mode, tracking.*, dataset.cache_dir, resume, threads are "
        "refused",
    )  # fmt: skip
    sel.add_argument(
        "--include-unfinished", action="store_true",
        help="also analyse runs that are not FINISHED (running, failed, killed)",
    )  # fmt: skip
    out = p.add_argument_group("what to write")
    out.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"report folder (default: {PROJECT_ROOT}/reports/<sweep folder name>/)",
    )
    out.add_argument(
        "--seed", default=None,
        help="Figure 1: the run seed whose probe targets are drawn (default: the smallest seed)",
    )  # fmt: skip
    out.add_argument(
        "--iterations", type=int, nargs="+", default=None, metavar="I",
        help="Figure 1: the iterations drawn as columns (default: 4 evenly chosen, first and "
        "last included)",
    )  # fmt: skip
    out.add_argument(
        "--select-by", choices=analysis.SELECT_BY, default="policy_value",
        help="the offline metric whose highest iteration is each run's selected policy: "
        "policy_value (the paper's, default) or model_survival (success from the dataset's "
        "episode starts on the rollout model)",
    )  # fmt: skip
    out.add_argument(
        "--no-peers", action="store_true",
        help="do not list the peers (python src/peers.py score: other libraries' algorithms on "
        "the same transitions, same evaluation) beside the runs; by default every peer run of "
        "the experiment on the runs' data is listed (peers.csv, comparison.csv, summary.md)",
    )  # fmt: skip
    out.add_argument(
        "--no-log", action="store_true",
        help="do not log the report back to MLflow as an analysis run (the selected policies "
        "are still registered: add --no-register for an analysis that writes nothing to MLflow)",
    )  # fmt: skip
    out.add_argument(
        "--no-register", action="store_true",
        help="do not register the runs' selected policies in the MLflow Model Registry "
        "(<experiment>-controller, alias 'selected')",
    )  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    uri = args.tracking_uri or analysis.default_uri(PROJECT_ROOT)
    try:
        filters = analysis.parse_filters(args.filter)
        if args.mode:
            filters["mode"] = args.mode
        if args.dynamics:
            filters["dynamics"] = args.dynamics
        client = analysis.open_store(uri)
        selection = analysis.select_runs(
            client,
            uri,
            args.experiment or _default_experiment(args.env),
            args.sweep,
            filters=filters,
            group_by=args.group_by,
            include_unfinished=args.include_unfinished,
        )
        out_dir = args.out or PROJECT_ROOT / "reports" / Path(selection.sweep.split(" + ")[0]).name
        report = analysis.write_report(
            client, selection, out_dir, seed=args.seed, iterations=args.iterations,
            select_by=args.select_by, peers=not args.no_peers,
        )  # fmt: skip
        print(f"report: {report.out_dir.resolve()} ({len(report.files)} files)")
        if report.peers is not None:
            print(
                f"peers: {len(report.peers)} run(s) beside the runs ({', '.join(sorted(set(report.peers['mode'])))}): "
                "comparison.csv, summary.md"
            )
        if not args.no_log:
            run_id = analysis.log_report(selection, report)
            target = analysis.analysis_experiment(selection.experiment)
            print(f"logged as MLflow run {run_id} (experiment {target!r}, {uri})")
        if not args.no_register:
            choices = registry.picks(report.selection, report.table, args.select_by)
            done = registry.register(
                client, selection.experiment, choices, select_by=args.select_by,
                sweep=selection.sweep,
            )  # fmt: skip
            print(done.describe())
    except (analysis.AnalysisError, ControllerError) as err:
        print(f"analyze: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
