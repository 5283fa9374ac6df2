"""SIGTERM at random moments (what Slurm sends on a requeue or pre-emption): 36 short runs (the
smoke config with 8 iterations, seeds 0-35, real processes of ``tests/run_job.py`` with the
lease renewed every 20 ms, so that the heartbeat writes all the time), each sent SIGTERM at a
random moment: a quarter 0-1.5 s after it holds its run (the kernels' loading, the data, the
first fit), the others 0-0.3 s after a random iteration's log line (a fit, a rollout kernel,
an evaluation, an MLflow write of the next iteration), so that most resume from a checkpoint. Each must end KILLED in an orderly way (exit status 130, never a
crash), its run KILLED with a released lease; then one relaunch of the sweep
continues every run to the history of an uninterrupted run (a reference sweep into another
experiment), every step once. Where each signal landed (the innermost qmax or library module of
the interrupted stack: a fit, a rollout or evaluation kernel, an MLflow write, ...) is printed.
"""

from __future__ import annotations

import collections
import os
import random
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from qmax.experiment import tracking
from sweeps import (
    CORE,
    SMOKE,
    Store,
    env,
    finish,
    start,
    sweep_args,
    uri_of,
    without_time,
)

pytestmark = [pytest.mark.slow, pytest.mark.long, pytest.mark.stress]

ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "tests" / "run_job.py"
RUNS = 36
PARALLEL = 3
HELD = "MLflow run "  # the runner's line once the run is claimed (and SIGTERM handled)
EXIT_S = 2.0  # the most seconds from a SIGTERM to the exit of a run it ends KILLED
ITERATIONS = 8  # longer than the smoke run's 3: signals land in every phase of the loop
LONGER = [*SMOKE, f"iterations={ITERATIONS}"]


def anchor_line(after: int | None) -> str:
    """The log line a signal is timed from: the run's claim (``after`` None), or the line that
    ends iteration ``after`` (qmax.loop.diagnostics)."""
    return HELD if after is None else f"iter {after:3d}/{ITERATIONS - 1} "


def terminate_at_random(i: int, folder: Path, after: int | None, delay: float) -> dict:
    """Seed ``i``: start it, send SIGTERM ``delay`` s after its log line :func:`anchor_line`
    (``after``); what happened."""
    barrier = folder / "go"
    args = [*LONGER, f"seed={i}", f"tracking.uri={uri_of(folder)}", "tracking.experiment=stress",
            f"dataset.cache_dir={folder / 'cache'}"]  # fmt: skip
    cmd = [
        sys.executable,
        str(JOB),
        "--beat",
        "0.02",
        str(barrier),
        f"seed={i}",
        str(i),
        str(folder),
    ]
    proc = subprocess.Popen(
        [*cmd, *args], cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    seen, sent = [], None
    for line in proc.stdout:
        seen.append(line)
        if anchor_line(after) in line and sent is None:
            time.sleep(delay)
            sent = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            break
    try:
        rest, _ = proc.communicate(timeout=300)
        exit_s = None if sent is None else time.monotonic() - sent
    except subprocess.TimeoutExpired:  # hung: faulthandler prints every thread's stack on SIGABRT
        proc.send_signal(signal.SIGABRT)
        rest, _ = proc.communicate(timeout=60)
        exit_s = None
    out = "".join(seen) + rest
    where = [
        t.split("terminated in ", 1)[1].strip() for t in out.splitlines() if "terminated in " in t
    ]
    return {"seed": i, "rc": proc.returncode, "out": out, "delay": delay, "after": after,
            "where": where[0] if where else None, "sent": sent is not None,
            "exit_s": exit_s}  # fmt: skip


def test_sigterm_at_random_moments_ends_killed_and_resumes_exactly(tmp_path):
    (tmp_path / "go").touch()
    reference = start(sweep_args(tmp_path, "reference", *LONGER, f"seed=range({RUNS})",
                                 "hydra/launcher=basic"))  # fmt: skip
    rng = random.Random(int(os.environ.get("QMAX_STRESS_SEED", "0")))
    # timed from the claim, a signal lands in the kernels' loading on a loaded machine (0-1.5 s:
    # 33 of 36 there, none after an iteration); timed from an iteration's line (none after the
    # second to last), in the loop. One that comes after the end finds a FINISHED run (counted,
    # not a failure)
    afters = [None if i % 4 == 0 else rng.randrange(ITERATIONS - 2) for i in range(RUNS)]
    delays = [rng.uniform(0.0, 1.5 if a is None else 0.3) for a in afters]
    t0 = time.monotonic()
    with ThreadPoolExecutor(PARALLEL) as pool:
        results = list(pool.map(
            lambda i: terminate_at_random(i, tmp_path, afters[i], delays[i]), range(RUNS)
        ))  # fmt: skip
    kill_wall = time.monotonic() - t0

    store = Store(tmp_path, "stress")
    runs = {int(r.data.tags["seed"]): r for r in store.runs()}
    # a signal that came once the run had FINISHED (rc 0; 130 when it came during the end's
    # store call, which finishes first; -SIGTERM after the job restored the default action)
    done = [
        r for r in results if "ends KILLED" not in r["out"] and r["rc"] in (0, 130, -signal.SIGTERM)
    ]
    for r in done:
        assert runs[r["seed"]].info.status == "FINISHED", r["out"][-3000:]
    killed = [r for r in results if r["rc"] == 130 and r not in done]
    crashed = [r for r in results if r not in done and r not in killed]
    assert not crashed, [(r["seed"], r["rc"], r["out"][-2000:]) for r in crashed]
    for r in killed:
        run = runs[r["seed"]]
        assert "ends KILLED" in r["out"] and "Traceback" not in r["out"], r["out"][-3000:]
        # from the signal to the process's exit (a kernel stops within a step; no teardown)
        assert r["exit_s"] is not None and r["exit_s"] < EXIT_S, (r["seed"], r["exit_s"])
        assert run.info.status == "KILLED", (r["seed"], run.info.status)
        lease = run.data.tags[tracking.LEASE_TAG]
        assert '"released": true' in lease, lease
    assert len(killed) >= 30, f"only {len(killed)} of {RUNS} runs were killed mid-run"
    logged = {r["seed"]: len(store.history(runs[r["seed"]].info.run_id).get("target_mean", []))
              for r in killed}  # fmt: skip

    t0 = time.monotonic()
    rc, out = finish(start(sweep_args(tmp_path, "stress", *LONGER, f"seed=range({RUNS})",
                                      "hydra/launcher=basic")), timeout=900)  # fmt: skip
    resume_wall = time.monotonic() - t0
    assert rc == 0, out[-3000:]
    rc, ref_out = finish(reference, timeout=900)
    assert rc == 0, ref_out[-3000:]
    ref = Store(tmp_path, "reference")
    ref_runs = {int(r.data.tags["seed"]): r for r in ref.runs()}
    after = {int(r.data.tags["seed"]): r for r in store.runs()}
    assert sorted(after) == list(range(RUNS))
    steps = 0
    for seed, run in after.items():
        assert run.info.status == "FINISHED"
        if seed in runs:
            assert run.info.run_id == runs[seed].info.run_id  # continued, not a new run
        hist = store.history(run.info.run_id)
        for key in CORE:
            assert [s for s, _ in hist[key]] == list(range(ITERATIONS)), (seed, key)
            steps += len(hist[key])
        assert without_time(hist) == without_time(ref.history(ref_runs[seed].info.run_id)), seed

    where = collections.Counter(r["where"] for r in killed)
    print(
        f"\n{RUNS} runs, SIGTERM {sum(r['sent'] for r in results)}x: {len(killed)} ended KILLED "
        f"(logged iterations before: {collections.Counter(logged.values())}), "
        f"{len(done)} had finished; no crash; {kill_wall:.0f} s; signal to exit at most "
        f"{max(r['exit_s'] for r in killed):.2f} s.\n"
        f"relaunch: all {RUNS} FINISHED, {steps} metric points checked against the reference, "
        f"{resume_wall:.0f} s.\nwhere the signals landed: {dict(where.most_common())}"
    )
