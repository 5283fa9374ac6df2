"""Run identity that survives a refactor: the numerics code version comes from the code's syntax
trees, so a comment, a docstring, formatting or the order of definitions keeps finished runs
skippable, and an arithmetic edit gives a new version. And the schema and the analysis load
without torch, numba or gymnasium."""

import shutil
import subprocess
import sys
from pathlib import Path

import qmax
from conftest import ROOT
from qmax import runner

PKG = Path(qmax.__file__).parent


def copy_of_package(tmp_path: Path) -> Path:
    dst = tmp_path / "qmax"
    shutil.copytree(PKG, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


def test_a_comment_or_docstring_edit_keeps_the_version_an_arithmetic_edit_changes_it(tmp_path):
    pkg = copy_of_package(tmp_path)
    version = runner.code_version(pkg)
    assert version == runner.code_version(PKG)  # a copy is the same code
    targets = pkg / "targets.py"
    edit(targets, '"""Eq. 5:', '"""Eq. 5 (the baseline, reworded):')  # a docstring
    edit(targets, "def bootstrap(", "# a new comment\n\n\ndef bootstrap(")  # a comment
    assert runner.code_version(pkg) == version
    # moving a function to the end of another numerics module keeps it too
    text = targets.read_text()
    start = text.index("def clip_targets(")
    end = text.index("def target_network_due(")
    moved, rest = text[start:end], text[:start] + text[end:]
    targets.write_text(rest)
    (pkg / "rollout.py").write_text((pkg / "rollout.py").read_text() + "\n\n" + moved)
    assert runner.code_version(pkg) == version
    edit(
        targets, "r_t + gamma * value_tp1.to(", "r_t + gamma * gamma * value_tp1.to("
    )  # arithmetic
    assert runner.code_version(pkg) != version


def test_the_loop_package_is_part_of_the_version(tmp_path):
    pkg = copy_of_package(tmp_path)
    version = runner.code_version(pkg)
    edit(pkg / "loop" / "modes.py", "floor = running.clone()", "floor = running.clone() * 1.0")
    assert runner.code_version(pkg) != version


def test_config_and_analysis_import_no_torch_numba_or_gymnasium():
    """In a fresh interpreter: the schema (what Hydra composes) and the analysis (what reads the
    store) load without the numerics stack."""
    code = (
        "import sys, qmax.config, qmax.analysis, qmax.choices, qmax.glossary\n"
        "heavy = [m for m in ('torch', 'numba', 'gymnasium') if m in sys.modules]\n"
        "print(heavy); sys.exit(1 if heavy else 0)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_the_implementing_tables_name_exactly_the_choices():
    """Each choice the config offers (qmax.choices) is implemented under the same name, and
    nothing is implemented that the config cannot choose."""
    from qmax import activations, backends, behaviour, choices, envs, learned, networks
    from qmax.loop import modes

    assert tuple(modes.MODES) == choices.MODES
    assert tuple(envs.ENVS) == choices.ENVS and envs.NAMES == choices.ENV_NAMES
    assert tuple(networks.ACTIVATIONS) == choices.ACTIVATIONS
    assert tuple(learned.ACTIVATIONS) == choices.MODEL_ACTIVATIONS
    assert set(activations.KERNEL) == set(choices.ACTIVATIONS)
    assert networks.HEADS == choices.HEADS and backends.BACKENDS == choices.BACKENDS
    for group, names in (
        ("mode", choices.MODES), ("env", choices.ENV_NAMES),
        ("dataset", choices.DATASETS + choices.DATA_REGIMES), ("dynamics", choices.DYNAMICS),
    ):  # fmt: skip
        stems = {p.stem for p in (ROOT / "conf" / group).glob("*.yaml")}
        assert stems == set(names), group
    # every regime but random (the paper's source) for every env with equations
    regimes = {f"{e}_{r}" for e in choices.ENVS for r in choices.DATA_REGIMES if r != "random"}
    assert {p.stem for p in (ROOT / "conf" / "dataset" / "regime").glob("*.yaml")} == regimes
    assert set(behaviour.BUILTIN) == set(choices.ENVS)
