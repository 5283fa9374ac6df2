"""A hyperparameter search on the offline metric (Optuna; the search extra): no simulator.

python src/search.py --study acrobot-expert --trials 30 -- env=acrobot dataset=expert experiment=offline
python src/search.py --study s1 --trials 5 --space optimizer.lr=float:0.001:0.03:log \\
    --space network.hidden=choice:[32],[64] -- experiment=smoke

Each trial is one qmax run (an MLflow run tagged search_study and search_trial, variant
search-<study>) of the overrides after `--` plus the trial's values, and its objective is the
highest policy_value_select over its iterations: the undiscounted return of pi_i on the rollout
model from the data's episode starts over eval.steps steps, one scale for every trial
(qmax.experiment.search). The default space (--space not given) is qmax's own settings:
optimizer.lr, network.hidden, fit.patience, rollout.horizon, network.average, policy.patience.

The study lives in Optuna's storage (--storage, default sqlite:///<project>/optuna.db; or
journal:FILE, Optuna's journal, a text file): run the same command again to continue it;
finished trials are kept, an interrupted one is asked again and its run continues where it
stopped. --copy-to STORAGE copies the study there and runs nothing (e.g. into a journal to
commit beside the study's report, and continue on another machine; --trials is not needed).
The trial view: optuna-dashboard on the storage, or the MLflow UI filtered by
tags.search_study. Exit status 2 with a message for a bad search or config.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax.choices import PROJECT_ROOT  # noqa: E402


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python src/search.py", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("--study", required=True, help="the Optuna study's name (and the runs' variant)")
    p.add_argument(
        "--trials", type=int, default=None, help="complete trials to reach (required to search)"
    )
    p.add_argument(
        "--space", action="append", default=None, metavar="KEY=SPEC",
        help="a searched key: KEY=float:LOW:HIGH[:log], KEY=int:LOW:HIGH[:STEP] or "
        "KEY=choice:V1,V2,.. (repeat; default: qmax's own settings)",
    )  # fmt: skip
    p.add_argument(
        "--storage", default=None,
        help="Optuna storage: an RDB URL or journal:FILE (default: sqlite optuna.db here)",
    )  # fmt: skip
    p.add_argument(
        "--copy-to", default=None, metavar="STORAGE",
        help="copy the study from --storage to STORAGE (e.g. journal:FILE) and run nothing",
    )  # fmt: skip
    p.add_argument(
        "--objective", default="policy_value_select", choices=("policy_value_select", "policy_value"),
        help="the offline metric whose highest value over the iterations a trial maximises",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="the sampler's seed (TPE)")
    p.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="qmax overrides of every trial"
    )
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    args = p.parse_args(argv)
    if args.trials is None and not args.copy_to:
        p.error("--trials is required (the number of complete trials to reach)")
    logging.basicConfig(
        level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
    )
    from hydra import compose, initialize_config_dir
    from hydra.core.config_store import ConfigStore
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from qmax.data.user_data import DatasetError
    from qmax.experiment import runner, search, tracking
    from qmax.experiment.config import ConfigError, QmaxConfig, run_name, typed
    from qmax.experiment.signals import exit_now, sigterm_as_interrupt

    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))
    sweep_dir = PROJECT_ROOT / "multirun" / f"search-{args.study}"

    def composed(overrides: list[str]):
        with initialize_config_dir(config_dir=str(PROJECT_ROOT / "conf"), version_base="1.3"):
            return compose(config_name="config", overrides=overrides)

    if args.copy_to:
        try:
            n = search.copy_study(
                args.study, args.storage or search.default_storage(), args.copy_to
            )
        except search.SearchError as err:
            print(f"search: error: {err}", file=sys.stderr)
            return 2
        print(f"search {args.study}: {n} trials copied to {args.copy_to}")
        return 0
    try:
        space = tuple(search.parse_param(i) for i in (args.space or search.DEFAULT_SPACE))
        s = search.SearchSettings(
            study=args.study, trials=args.trials, space=space, base=tuple(args.overrides),
            storage=args.storage or search.default_storage(), objective=args.objective,
            seed=args.seed, sweep_dir=str(sweep_dir),
        )  # fmt: skip
        s.check()
        base = typed(
            composed(list(args.overrides))
        )  # the shared settings, checked before any trial
        client_uri = tracking.resolve_uri(base.tracking.uri, PROJECT_ROOT)

        def run_trial(overrides: list[str], number: int) -> str:
            cfg = composed(overrides)
            tags = ((search.STUDY_TAG, args.study), (search.TRIAL_TAG, str(number)))
            job = tracking.JobInfo(
                name=run_name(overrides), sweep_dir=str(sweep_dir), job_num=number, tags=tags
            )
            return runner.run(cfg, job)

        def objective_of(run_id: str) -> float:
            client, _ = tracking.connect(client_uri, str(base.tracking.experiment))
            return search.objective_value(client, run_id, args.objective)

        with sigterm_as_interrupt():  # SIGTERM as Ctrl-C: the trial is asked again on resume
            study = search.run_search(s, run_trial, objective_of, base.eval.steps, say=print)
    except KeyboardInterrupt:
        print(
            f"search {args.study}: interrupted; run the same command to continue it",
            file=sys.stderr,
        )
        exit_now(130)
    except (
        search.SearchError, ConfigError, DatasetError, tracking.TrackingError, HydraException,
        OmegaConfBaseException,
    ) as err:  # fmt: skip
        print(f"search: error: {str(err).strip()}", file=sys.stderr)
        return 2
    print("\n".join(search.summary_lines(study, args.objective)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
