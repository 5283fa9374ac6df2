"""``qmax.experiment.requeue``: submitit's real Slurm watcher, polling a scripted ``sacct`` (an
executable on ``PATH`` that answers the state written to a file, as Slurm's accounting answers
after a node failure: ``NODE_FAIL`` for a moment, then the requeued record), waits through an ended state that turns into a requeue and ends at one that lasts the
grace period; ``COMPLETED`` ends at once. The node failure and the requeue themselves on real
clusters: ``tests/test_nodeloss.py``, ``tests/test_slurm.py``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qmax.experiment import requeue

ROOT = Path(__file__).resolve().parents[1]
JOB = "41_0"  # an array job's task, as the submitit_slurm launcher submits them


@pytest.fixture
def sacct(tmp_path, monkeypatch):
    """``set(state)``: what the ``sacct`` on ``PATH`` answers for :data:`JOB` from now on."""
    state = tmp_path / "state"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    exe = bin_dir / "sacct"
    exe.write_text(f'#!/bin/sh\necho "JobID|State|NodeList"\necho "{JOB}|$(cat {state})|qmxc-n2"\n')
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    return state.write_text


def _watcher():
    from submitit.slurm.slurm import SlurmInfoWatcher

    requeue.install()
    watcher = SlurmInfoWatcher(delay_s=60)
    watcher.register_job(JOB)
    return watcher


def _poll(watcher, state: str, set_state) -> bool:
    """One sacct poll answering ``state``; whether the watcher then counts the job done (the
    launcher's question, asked of the cache as ``Job.done`` asks between polls)."""
    set_state(state)
    watcher.update()
    assert watcher.get_state(JOB, mode="cache") == state  # the scripted sacct was the one polled
    return watcher.is_done(JOB, mode="cache")


def test_a_node_fail_followed_by_the_requeued_record_is_waited_through(sacct):
    watcher = _watcher()
    assert not _poll(watcher, "RUNNING", sacct)
    assert not _poll(watcher, "NODE_FAIL", sacct)  # the ~2 s before the requeued record
    assert JOB not in watcher._finished  # not cached as final: the next poll asks sacct again
    assert not _poll(watcher, "PENDING", sacct)  # requeued (BeginTime: held back)
    assert not _poll(watcher, "RUNNING", sacct)  # on another node
    assert not _poll(watcher, "NODE_FAIL", sacct)  # that node fails too: a new grace period
    assert not _poll(watcher, "RUNNING", sacct)
    assert not _poll(watcher, "FAILED", sacct)  # any ended state is held the same way
    assert not _poll(watcher, "REQUEUED", sacct)
    assert not _poll(watcher, "RUNNING", sacct)
    assert _poll(watcher, "COMPLETED", sacct)


def test_completed_is_final_at_once(sacct):
    watcher = _watcher()
    assert _poll(watcher, "COMPLETED", sacct)
    assert JOB in watcher._finished


@pytest.mark.parametrize("state", ["NODE_FAIL", "FAILED", "CANCELLED by 0", "OUT_OF_MEMORY"])
def test_an_ended_state_that_lasts_the_grace_period_is_final(sacct, monkeypatch, state):
    monkeypatch.setattr(requeue, "NODE_FAIL_GRACE_S", 0.5)
    watcher = _watcher()
    assert not _poll(watcher, state, sacct)
    time.sleep(0.2)
    assert not _poll(watcher, state, sacct)  # 0.2 s of the 0.5
    time.sleep(0.4)
    assert _poll(watcher, state, sacct)  # not requeued: the sweep reports the job failed
    assert JOB in watcher._finished


def test_grace_is_measured_between_polls():
    assert not requeue.node_fail_is_final(100.0, 100.0, 120.0)
    assert not requeue.node_fail_is_final(100.0, 219.9, 120.0)
    assert requeue.node_fail_is_final(100.0, 220.0, 120.0)


@pytest.mark.parametrize(("launcher", "installed"), [("basic", False), ("submitit_slurm", True)])
def test_the_callback_installs_it_for_submitit_launchers_only(launcher, installed):
    """The project's Hydra config (``hydra.callbacks.slurm_requeue``) composed with a launcher,
    its callbacks instantiated and started as Hydra starts a multirun, in a fresh process."""
    code = f"""
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
import main  # noqa: F401 (the entry point: its config schema, as a sweep composes it)
with initialize_config_dir(config_dir="{ROOT / "conf"}", version_base="1.3"):
    cfg = compose("config", overrides=["hydra/launcher={launcher}"], return_hydra_config=True)
for cb in cfg.hydra.callbacks.values():
    instantiate(cb).on_multirun_start(config=cfg)
from submitit.slurm.slurm import SlurmInfoWatcher
print(getattr(SlurmInfoWatcher, "_qmax_requeue_aware", False))
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT / "src", check=True
    )
    assert out.stdout.strip().splitlines()[-1] == str(installed), out.stderr[-2000:]
