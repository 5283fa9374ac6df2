"""Shared test setup (qmax tests): one torch thread, so timings and float reductions are stable;
and the real Hydra composition of conf/ as the typed config the runner passes down."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from qmax.config import QmaxConfig, typed

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    torch.set_num_threads(1)


def register() -> None:
    """The schema and resolver, registered as src/main.py does."""
    ConfigStore.instance().store(name="qmax_schema", node=QmaxConfig)
    if not OmegaConf.has_resolver("project_root"):
        OmegaConf.register_new_resolver("project_root", lambda: str(ROOT))


def compose_config(*overrides: str):
    """``conf/config.yaml`` composed by Hydra with ``overrides`` (a DictConfig, validated)."""
    register()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def typed_config(*overrides: str) -> QmaxConfig:
    """The typed config object of ``overrides`` (what ``qmax.runner.run`` hands the loop)."""
    return typed(compose_config(*overrides))
