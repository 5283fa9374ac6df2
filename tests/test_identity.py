"""Run identity that survives a refactor and follows the folders: the code version comes from
the syntax trees of the hashed rooms (``qmax.experiment.identity.HASHED_ROOMS``), recursively, so
a comment, a docstring, an import, formatting or the order of definitions keeps finished runs
skippable, and an arithmetic edit or a new function anywhere in a room gives a new version. The
hashed rooms import only hashed code (and the vocabulary), and no qmax module imports itself
through others. And the schema and the analysis load without torch, numba or gymnasium."""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import qmax
from conftest import ROOT
from qmax.experiment import identity

PKG = Path(qmax.__file__).parent
# what hashed code may import beyond the hashed rooms: the vocabulary (names and enumerations,
# no arithmetic) and, for type annotations only, the typed config
ALLOWED = {"qmax", "qmax.choices", "qmax.glossary"}
TYPE_ONLY = {"qmax.experiment.config"}


def copy_of_package(tmp_path: Path) -> Path:
    dst = tmp_path / "qmax"
    shutil.copytree(PKG, dst, ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


def test_a_comment_docstring_or_import_edit_keeps_the_version_an_arithmetic_edit_changes_it(
    tmp_path,
):
    pkg = copy_of_package(tmp_path)
    version = identity.code_version(pkg)
    assert version == identity.code_version(PKG)  # a copy is the same code
    targets = pkg / "method" / "targets.py"
    edit(targets, '"""Eq. 5:', '"""Eq. 5 (the baseline, reworded):')  # a docstring
    edit(targets, "def bootstrap(", "# a new comment\n\n\ndef bootstrap(")  # a comment
    edit(targets, "import torch\n", "import torch\nimport math  # noqa: F401\n")  # an import
    assert identity.code_version(pkg) == version
    # moving a function to the end of another hashed module keeps it too
    text = targets.read_text()
    start = text.index("def clip_targets(")
    end = text.index("def target_network_due(")
    moved, rest = text[start:end], text[:start] + text[end:]
    targets.write_text(rest)
    rollout = pkg / "method" / "rollout.py"
    rollout.write_text(rollout.read_text() + "\n\n" + moved)
    assert identity.code_version(pkg) == version
    edit(targets, "r_t + gamma * value_tp1.to(", "r_t + gamma * gamma * value_tp1.to(")
    assert identity.code_version(pkg) != version


def test_every_hashed_room_is_hashed_whole_and_recursively(tmp_path):
    """A new function in a new file beside the learned ensemble changes the version; a new
    docstring-only file, or one of imports, does not; an edit in any room's nested module does."""
    pkg = copy_of_package(tmp_path)
    version = identity.code_version(pkg)
    learned = pkg / "models" / "learned"
    (learned / "notes.py").write_text(
        '"""Only a docstring."""\n\nfrom __future__ import annotations\n'
    )
    assert identity.code_version(pkg) == version
    (learned / "extra.py").write_text('"""A helper."""\n\n\ndef twice(x):\n    return 2 * x\n')
    assert identity.code_version(pkg) != version
    (learned / "extra.py").unlink()
    assert identity.code_version(pkg) == version
    for room in identity.HASHED_ROOMS:  # every room is in the version
        module = sorted((pkg / room).rglob("*.py"))[-1]
        before = identity.code_version(pkg)
        module.write_text(module.read_text() + "\n\nHASH_PROBE = 1\n")
        assert identity.code_version(pkg) != before, module


def test_a_missing_room_fails_loudly(tmp_path):
    pkg = copy_of_package(tmp_path)
    shutil.rmtree(pkg / "compiled")
    with pytest.raises(RuntimeError, match="hashed room 'compiled' is missing"):
        identity.code_version(pkg)


def test_unhashed_rooms_are_not_in_the_version(tmp_path):
    pkg = copy_of_package(tmp_path)
    version = identity.code_version(pkg)
    for path in (pkg / "experiment" / "runner.py", pkg / "interop" / "peers.py",
                 pkg / "analysis" / "stats.py"):  # fmt: skip
        path.write_text(path.read_text() + "\n\nHASH_PROBE = 1\n")
    assert identity.code_version(pkg) == version


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """``(module, type_only)`` for every qmax import of ``path``, those inside functions too; a
    ``from X import name`` of a submodule ``X.name`` counts as that submodule."""
    tree = ast.parse(path.read_text())
    type_only_nodes = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", "") == "TYPE_CHECKING":
            type_only_nodes |= {id(n) for b in node.body for n in ast.walk(b)}
    out = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                is_module = (PKG.parent / sub.replace(".", "/")).with_suffix(".py").is_file() or (
                    PKG.parent / sub.replace(".", "/") / "__init__.py"
                ).is_file()
                names.append(sub if is_module else node.module)
        out += [(n, id(node) in type_only_nodes) for n in names if n.split(".")[0] == "qmax"]
    return out


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py")) if "__pycache__" not in p.parts}


def test_hashed_code_imports_only_hashed_code():
    hashed = tuple(f"qmax.{room}" for room in identity.HASHED_ROOMS)

    def is_hashed(name: str) -> bool:
        return any(name == h or name.startswith(h + ".") for h in hashed)

    bad = []
    for name, path in _modules().items():
        if not is_hashed(name):
            continue
        for imported, type_only in _imports(path):
            ok = is_hashed(imported) or imported in ALLOWED or (type_only and imported in TYPE_ONLY)
            if not ok:
                bad.append(f"{name} imports {imported}")
    assert bad == []


def test_no_import_cycle_among_qmax_modules():
    """Counting imports inside functions (not those under TYPE_CHECKING): the modules' import
    graph has no cycle (a package's ``__init__`` counts as the package)."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        edges = set()
        for imported, type_only in _imports(path):
            if type_only:
                continue
            parts = imported.split(".")
            # importing a.b.c runs a.b's __init__ first, unless the importer is inside a.b
            for k in range(2, len(parts) + 1):
                target = ".".join(parts[:k])
                inside = name == target or name.startswith(target + ".")
                if target in mods and target != name and (k == len(parts) or not inside):
                    edges.add(target)
        graph[name] = edges
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert cycles == []


def test_config_and_analysis_import_no_torch_numba_or_gymnasium():
    """In a fresh interpreter: the schema (what Hydra composes) and the analysis (what reads the
    store) load without the numerics stack."""
    code = (
        "import sys, qmax.experiment.config, qmax.analysis, qmax.choices, qmax.glossary\n"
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
    from qmax import choices, envs
    from qmax.data import behaviour
    from qmax.loop import modes
    from qmax.method import activations, backends, networks
    from qmax.models import learned

    assert tuple(modes.MODES) == choices.MODES
    assert tuple(envs.ENVS) == choices.ENVS and envs.NAMES == choices.ENV_NAMES
    assert tuple(envs.OBSERVED) == choices.OBSERVED_ENVS
    assert tuple(envs.GRIDDED) == choices.GRIDDED_ENVS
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
    # every regime but random (the paper's source) for every env that collects from Gymnasium
    collecting = (*choices.ENVS, *choices.OBSERVED_ENVS, *choices.GRIDDED_ENVS)
    regimes = {f"{e}_{r}" for e in collecting for r in choices.DATA_REGIMES if r != "random"}
    assert {p.stem for p in (ROOT / "conf" / "dataset" / "regime").glob("*.yaml")} == regimes
    assert set(behaviour.BUILTIN) == set(collecting)
