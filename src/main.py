"""Entry point: compose the Hydra config, then hand it to ``qmax.runner.run``.

python src/main.py                                   # the paper's experiment, max mode, seed 0
python src/main.py -m mode=baseline,max seed='range(10)'   # the paper's sweep
python src/main.py experiment=smoke                  # a tiny run, seconds
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

sys.path.insert(0, str(Path(__file__).resolve().parent))  # run from a checkout without installing

from qmax.config import QmaxConfig, run_name  # noqa: E402
from qmax.runner import PROJECT_ROOT, JobInfo, run  # noqa: E402

ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
if not OmegaConf.has_resolver("project_root"):
    OmegaConf.register_new_resolver("project_root", lambda: str(PROJECT_ROOT))

log = logging.getLogger("qmax")


def job_info() -> JobInfo:
    hc = HydraConfig.get()
    multirun = str(hc.mode) == "RunMode.MULTIRUN"
    return JobInfo(
        name=run_name(list(hc.overrides.task)),
        sweep_dir=str(Path(hc.sweep.dir if multirun else hc.run.dir).resolve()),
        job_num=int(hc.job.num) if multirun else 0,
        hydra_dir=Path(hc.runtime.output_dir) / hc.output_subdir if hc.output_subdir else None,
    )


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    run(cfg, job_info())


if __name__ == "__main__":
    main()
