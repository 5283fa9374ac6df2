"""Shared test setup (qmax tests): one torch thread, so timings and float reductions are stable;
and the real Hydra composition of conf/ as the typed config the runner passes down."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from qmax.experiment.config import QmaxConfig, typed

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"

# The test files that take longest, longest first (measured on a fresh clone, cold kernel caches:
# their subprocesses, stores and compiled kernels). `make test` distributes whole files
# (--dist loadfile) in collection order (--no-loadscope-reorder), each worker taking the next file
# when it is done, so these go first and the many short files fill in at the end: the workers
# finish together. A file not listed keeps its place after them; a wrong order only costs time.
# test_kernels.py is first although shorter: it compiles each env's kernels of the paper's
# network into the shared disk cache (`qmax.compiled.kernels.kernel_dir`), so that test_sweep.py (with two
# workers, next on the same one) sweeps acrobot and mountain car in subprocesses on warm kernels.
LONGEST_FIRST = (
    "test_kernels.py", "test_reliability.py", "test_sweep.py", "test_analysis.py",
    "test_registry.py", "test_export.py", "test_per_action.py", "test_learned_kernels.py",
    "test_learned.py", "test_average.py", "test_loop.py", "test_normalize.py",
)  # fmt: skip


def pytest_collection_modifyitems(items):
    """The files of :data:`LONGEST_FIRST` first, in that order (a stable sort: within a file, and
    among the other files, the order stays the collection's)."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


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


def compose_in(conf, *overrides: str):
    """``config.yaml`` of the config folder ``conf`` (e.g. a test's edited copy of conf/) composed
    with ``overrides``, Hydra's global state cleared before and after."""
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
            return compose(config_name="config", overrides=list(overrides))
    finally:
        GlobalHydra.instance().clear()


def typed_config(*overrides: str) -> QmaxConfig:
    """The typed config object of ``overrides`` (what ``qmax.experiment.runner.run`` hands the loop)."""
    return typed(compose_config(*overrides))


def cartpole_loop(d, *overrides: str, on_iteration=None, resume=None):
    """``qmax.loop.run_loop`` on data ``d`` with cart-pole's true equations and the config ``overrides``."""
    from qmax import loop
    from qmax.envs import cartpole
    from qmax.models import EquationsModel

    return loop.run_loop(
        d, loop.Settings.of(typed_config(*overrides)), env=cartpole.ENV, model=EquationsModel(cartpole.ENV),
        on_iteration=on_iteration, resume=resume,
    )  # fmt: skip


def untimed(metrics: dict[str, float]) -> dict[str, float]:
    """The metrics without the wall times (which differ between equal runs)."""
    return {k: v for k, v in metrics.items() if not k.startswith("time_")}


def same_and_resumed(run, after: int = 1):
    """``run(on_iteration=None, resume=None)`` (a loop's results) twice and resumed from its
    state after iteration ``after``: asserts the same metrics (but the times) and checkpoints,
    to the bit; returns the first run's results."""
    full = run()
    states = []
    again = run(on_iteration=lambda r, s: states.append(s))
    resumed = run(resume=states[after])
    for a, b in [*zip(full, again, strict=True), *zip(full[after + 1 :], resumed, strict=True)]:
        assert a.iteration == b.iteration and untimed(a.metrics) == untimed(b.metrics)
        assert all(torch.equal(a.q_state[k], b.q_state[k]) for k in a.q_state)
    return full


@pytest.fixture(scope="module")
def small_cartpole_data(tmp_path_factory):
    """1,500 random-policy cart-pole transitions."""
    from qmax import data
    from qmax.envs import cartpole

    return data.load_or_collect(cartpole.ENV, tmp_path_factory.mktemp("data"), 1500, 0)


@pytest.fixture(scope="session")
def bed():
    """The multi-node test bed's client variables (:func:`testbed.client_env`), or a skip saying
    why not. Used when it is up; brought up (and down again when the session ends) when this runs
    as root with network namespaces and the Slurm packages. Session-scoped: the tests that use it
    share one `up`, and each leaves it as it found it (every node back)."""
    import testbed

    started = False
    if testbed.script("status").returncode != 0:
        why = testbed.why_not()
        if why:
            pytest.skip(why)
        up = testbed.script("up", timeout=600)
        started = True
        if up.returncode != 0:
            testbed.script("down", timeout=180)
            pytest.skip(f"scripts/netns_cluster.sh up failed: {(up.stderr or up.stdout)[-500:]}")
    yield testbed.client_env()
    if started:
        testbed.script("down", timeout=180)
