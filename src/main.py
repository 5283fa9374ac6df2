"""Entry point: compose the Hydra config, then hand it to ``qmax.experiment.runner.run``.

python src/main.py                                   # the paper's experiment, max mode, seed 0
python src/main.py -m mode=baseline,max seed='range(10)'   # the paper's sweep
python src/main.py experiment=smoke                  # a tiny run, seconds
"""

from __future__ import annotations

import faulthandler
import logging
import os
import shlex
import sys
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax.choices import PROJECT_ROOT  # noqa: E402
from qmax.data.user_data import DatasetError  # noqa: E402
from qmax.experiment.config import ConfigError, QmaxConfig, run_name  # noqa: E402
from qmax.experiment.runner import run  # noqa: E402
from qmax.experiment.signals import exit_now  # noqa: E402
from qmax.experiment.tracking import (  # noqa: E402
    JobInfo,  # noqa: E402
    LiveRunError,
    TrackingError,
)

ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
if not OmegaConf.has_resolver("project_root"):
    OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))

log = logging.getLogger("qmax")


def job_info() -> JobInfo:
    hc = HydraConfig.get()
    multirun = str(hc.mode) == "RunMode.MULTIRUN"
    out = Path(hc.runtime.output_dir)
    overrides = list(hc.overrides.task)
    resume = [] if cfg_resume(overrides) else ["resume=auto"]
    return JobInfo(
        name=run_name(list(hc.overrides.task)),
        sweep_dir=str(Path(hc.sweep.dir if multirun else hc.run.dir).resolve()),
        job_num=int(hc.job.num) if multirun else 0,
        hydra_dir=out / hc.output_subdir if hc.output_subdir else None,
        log_file=out / f"{hc.job.name}.log",
        command=shlex.join(["python", _script(), *overrides, *resume]),
    )


def cfg_resume(overrides: list[str]) -> bool:
    """Whether the job's own overrides resume an interrupted run (``resume`` auto or wait, the
    default auto; not ``resume=never``)."""
    given = [o.split("=", 1)[1] for o in overrides if o.startswith("resume=")]
    return not given or given[-1] != "never"


def _script() -> str:
    """This file as the user would type it: relative to the working folder where it is inside."""
    here = Path(__file__).resolve()
    try:
        return str(here.relative_to(Path.cwd()))
    except ValueError:
        return str(here)


# Errors about the user's input or the store: one line and exit status 2 (no traceback unless
# HYDRA_FULL_ERROR=1); anything else is Hydra's usual report.
USER_ERRORS = (ConfigError, DatasetError, TrackingError, LiveRunError)


# A crash in native code (a segfault) prints every thread's Python stack to stderr (the job's
# log under Slurm) instead of dying without a trace.
faulthandler.enable()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    job = job_info()
    try:
        run(cfg, job)
    except USER_ERRORS as err:
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        log.error("%s", err)  # one line, on the terminal and in the job's log
        sys.exit(2)
    except KeyboardInterrupt as err:  # Ctrl-C, or SIGTERM (qmax.experiment.signals)
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        if not hasattr(err, "qmax_ended"):  # before the run was claimed: nothing to end
            log.error("%s: interrupted (%s) before its run started", job.name, err or "Ctrl-C")
        exit_now(130)  # the sweep stops (the shell's status of an interrupted command)


if __name__ == "__main__":
    main()
