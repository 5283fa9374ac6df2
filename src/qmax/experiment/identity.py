"""A run's identity: the resolved config and the code version of the hashed rooms.

The rooms of :data:`HASHED_ROOMS` are the code that computes a run's numbers; each is a folder
of ``src/qmax/`` hashed whole, recursively. Every other folder (``experiment/``, ``analysis/``,
``interop/``) and the vocabulary modules (``choices``, ``glossary``) record, read or ship numbers
and can change without invalidating a finished run. So a path tells a contributor what an edit
costs: a change under a hashed room gives a new :func:`code_version`, and finished runs are
neither skipped nor resumed by the new code.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import socket
import subprocess
from pathlib import Path

import qmax
from qmax.choices import PROJECT_ROOT
from qmax.experiment.config import is_identity_key, params

# the rooms whose code decides a run's numbers (folders of src/qmax/, hashed recursively)
HASHED_ROOMS = ("method", "envs", "models", "compiled", "loop", "data")


class _Syntax(ast.NodeTransformer):
    """What a module computes, as syntax: docstrings and imports taken out (imports name where
    code lives, not what it computes; a ``TYPE_CHECKING`` block of imports goes with them)."""

    def visit_Import(self, node):  # noqa: N802 (ast's names)
        return None

    visit_ImportFrom = visit_Import  # noqa: N815

    def generic_visit(self, node):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:]
        super().generic_visit(node)
        if isinstance(node, ast.If) and not node.body and not node.orelse:
            return None  # a block that held only imports
        if not isinstance(node, ast.Module) and hasattr(node, "body") and node.body == []:
            node.body = [ast.Pass()]  # a definition that held only a docstring or imports
        return node


def code_fingerprints(source: str) -> list[str]:
    """The top-level statements of a module's code, each as its syntax tree without docstrings,
    imports, comments, formatting or positions (``ast.dump``). A module of only a docstring and
    imports has none."""
    return list(_fingerprints(source))


@functools.lru_cache(maxsize=512)
def _fingerprints(source: str) -> tuple[str, ...]:
    # keyed by the source text itself: a process that runs many runs parses each module once
    tree = _Syntax().visit(ast.parse(source))
    return tuple(ast.dump(node) for node in tree.body)


def hashed_files(package: Path) -> list[Path]:
    """Every ``.py`` of the hashed rooms of ``package``, recursively; a missing room is an error
    (a renamed room must be renamed in :data:`HASHED_ROOMS` too, never skipped)."""
    files = []
    for room in HASHED_ROOMS:
        path = package / room
        if not (path / "__init__.py").is_file():
            raise RuntimeError(
                f"hashed room {room!r} is missing from {package} (no {room}/__init__.py): the "
                "code version would leave its code out; see qmax.experiment.identity.HASHED_ROOMS"
            )
        files += sorted(p for p in path.rglob("*.py") if "__pycache__" not in p.parts)
    return files


def code_version(package: Path | None = None) -> str:
    """SHA-256 (12 hex) of the hashed rooms' code, as syntax: editing a comment, a docstring or
    an import, reformatting, reordering definitions or moving one between hashed modules keeps
    the version (finished runs stay skippable); changing what any statement computes, or adding
    one, gives a new one."""
    pkg = Path(qmax.__file__).parent if package is None else package
    prints = []
    for path in hashed_files(pkg):
        prints += code_fingerprints(path.read_text())
    return hashlib.sha256("\n".join(sorted(prints)).encode()).hexdigest()[:12]


def run_key(plain_cfg: dict, data_digest: str = "", version: str | None = None) -> str:
    """Identity of a run: the resolved config minus where-it-goes keys, plus the code version
    (``version``, else :func:`code_version`) and the data's digest (a user's dataset: the SHA-256
    of its contents, so a new file at the same path is a new run; a controller's data: the
    controller's). Unset :data:`qmax.experiment.config.ADDED_KEYS` are left out
    (:func:`qmax.experiment.config.params`), so that runs logged before those keys existed keep
    their key."""
    flat = params(plain_cfg)
    ident = {k: v for k, v in flat.items() if is_identity_key(k)}
    blob = (
        json.dumps(ident, sort_keys=True, default=str) + (version or code_version()) + data_digest
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def git_commit() -> str:
    """The checkout's commit (``--dirty`` when edited), or ``unknown`` outside git."""
    try:
        out = subprocess.run(
            ["git", "-C", str(PROJECT_ROOT), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True, text=True, timeout=5, check=True,
        )  # fmt: skip
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def identity_tags(env, dataset: str, data_tags: dict, key: str, version: str) -> dict[str, str]:
    """The tags every run logs, a qmax run's and a peer's alike: the environment's dimensions,
    the dataset (its source and what the source says of it), the identity (run key, code
    version, commit) and the host it ran on."""
    return {
        "env": env.name,
        "state_dim": str(env.state_dim),
        "n_actions": str(env.n_actions),
        "dataset": dataset,
        **data_tags,
        "run_key": key,
        "code_version": version,
        "git_commit": git_commit(),
        "host": socket.gethostname(),  # the node the run (its latest launch) ran on
    }
