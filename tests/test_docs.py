"""The documentation's generated parts and its hygiene: the hook's generators (docs/hooks/generate.py)
produce every metric and every config key without a warning, no committed docs file carries an
absolute local path, and `make ui`'s address lands on an experiment's runs."""

from __future__ import annotations

import importlib.util
import logging
import re
import sqlite3
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def generate():
    return _load(ROOT / "docs" / "hooks" / "generate.py", "docs_generate")


def test_metrics_table_lists_every_metric(generate, caplog):
    from qmax.glossary import METRICS

    with caplog.at_level(logging.WARNING):
        table = generate.metrics_table()
    assert not caplog.records
    for name in METRICS:
        assert f"| `{name}` |" in table


def test_config_reference_lists_every_schema_key_and_warns_about_nothing(generate, caplog):
    with caplog.at_level(logging.WARNING):
        text = generate.config_reference()
        keys = generate.schema_keys()
    assert not caplog.records, [r.getMessage() for r in caplog.records]
    for key in keys:
        assert f"`{key}`" in text
    for group in ("mode", "env", "dataset", "experiment"):
        assert f"{{#group-{group}}}" in text
    assert "`baseline`: Eq. 5" in text  # each option's own comment where they differ


def test_the_hook_replaces_markers_and_flags_unknown_ones(generate, caplog):
    class Page:
        class file:
            src_path = "x.md"

    out = generate.on_page_markdown("a\n<!-- generated: metrics -->\nb", Page, None, None)
    assert "| `target_mean` |" in out and "generated:" not in out
    with caplog.at_level(logging.WARNING):
        generate.on_page_markdown("<!-- generated: nope -->", Page, None, None)
    assert "unknown generated part" in caplog.text


def test_md_text_escapes_outside_code_only(generate):
    assert generate.md_text("a | b `x|y` <p>") == "a \\| b `x|y` &lt;p&gt;"


def test_no_absolute_local_paths_in_docs():
    pattern = re.compile(r"(?<![\w.])/(?:work|home|root|Users)/|sqlite:////")
    offenders = []
    for path in sorted((ROOT / "docs").rglob("*")):
        if path.suffix in {".md", ".json", ".csv", ".txt", ".py", ".yml"}:
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    offenders.append(f"{path.relative_to(ROOT)}:{n}: {line[:120]}")
    assert not offenders, "\n".join(offenders)


def test_ui_url_opens_the_experiments_runs(tmp_path):
    ui = _load(ROOT / "scripts" / "ui_url.py", "ui_url")
    db = tmp_path / "mlflow.db"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE experiments (experiment_id INTEGER, name TEXT, lifecycle_stage TEXT)")
    con.execute(
        "INSERT INTO experiments VALUES (0, 'Default', 'active'), (3, 'qmax-cartpole', 'active')"
    )
    con.commit()
    con.close()
    view = "?workflowType=machine_learning"
    assert ui.ui_url(db, "qmax-cartpole") == f"http://127.0.0.1:5000/#/experiments/3{view}"
    assert ui.ui_url(db, "other", port=5001) == f"http://127.0.0.1:5001/#/experiments{view}"
    assert ui.ui_url(tmp_path / "none.db", "qmax-cartpole").endswith(f"/#/experiments{view}")
