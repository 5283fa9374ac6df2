"""Small real runs for the controller and registry tests: ``qmax.experiment.runner.run`` on a composed config
(``experiment=smoke``) into a store the test owns, and the two CLIs loaded from ``src/``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from conftest import ROOT, compose_config
from qmax.experiment import runner


def small_run(uri: str, tmp: Path, *overrides: str, seed: int = 0, job: int = 0) -> str:
    """One ``experiment=smoke`` run of ``overrides`` into ``uri`` (dataset cache and sweep folder
    under ``tmp``); returns its MLflow run id."""
    cfg = compose_config(
        "experiment=smoke", f"seed={seed}", f"tracking.uri={uri}",
        f"dataset.cache_dir={tmp}/cache", *overrides,
    )  # fmt: skip
    job_info = runner.JobInfo(name=f"seed={seed}", sweep_dir=str(tmp / "sweep"), job_num=job)
    return runner.run(cfg, job_info)


def cli(name: str):
    """``src/<name>.py`` as a module (its ``main(argv)`` returns the exit status)."""
    spec = importlib.util.spec_from_file_location(f"{name}_cli", ROOT / "src" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
