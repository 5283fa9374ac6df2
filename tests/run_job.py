"""One launch of a config as a real process, for the claim-race and the SIGTERM stress tests: ``qmax.experiment.runner.run`` on the
composed config ``OVERRIDES...``, started only once the file ``BARRIER`` exists (so that all the
launches of a test reach the store within milliseconds of each other); ``BARRIER.ready.JOB_NUM``
says that it is waiting. Prints ``run <id>`` and
exits 0, or prints the one-line error of a live run and exits 2, as ``src/main.py`` does.

python tests/run_job.py [--meet N] [--beat S] BARRIER NAME JOB_NUM SWEEP_DIR OVERRIDES...
"""

from __future__ import annotations

import faulthandler
import logging
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest import compose_config  # noqa: E402
from qmax.experiment import runner, signals, tracking  # noqa: E402


def meet_after_the_first_look(barrier: str, job_num: str, n: int, timeout: float = 300) -> None:
    """Patch ``tracking.find_run``: its first call returns once N launches made theirs."""
    original, looked = tracking.find_run, []

    def find_then_meet(*args, **kwargs):
        found = original(*args, **kwargs)
        if not looked:
            looked.append(True)
            Path(f"{barrier}.found.{job_num}").touch()
            deadline = time.monotonic() + timeout
            while not all(Path(f"{barrier}.found.{i}").exists() for i in range(n)):
                if time.monotonic() > deadline:
                    raise RuntimeError("the other launches did not look at the store")
                time.sleep(0.005)
        return found

    tracking.find_run = find_then_meet


def where(err: BaseException) -> str:
    """``module.function`` of the frame the signal interrupted (the handler's caller), and of
    the innermost qmax frame when that one is a library's."""
    frames = [f for f in traceback.extract_tb(err.__traceback__) if f.name != "_raise_terminated"]

    def name(f) -> str:
        path = Path(f.filename)
        parts = path.with_suffix("").parts
        top = next((i for i, p in enumerate(parts) if p in ("qmax", "site-packages")), None)
        if top is None:
            mod = path.stem
        else:
            mod = ".".join(parts[top + (parts[top] == "site-packages") :])
        return f"{mod}.{f.name}"

    inner = name(frames[-1]) if frames else "?"
    ours = [f for f in frames if "/qmax/" in f.filename]
    return inner if not ours or name(ours[-1]) == inner else f"{inner} (in {name(ours[-1])})"


def main(argv: list[str]) -> int:
    meet = 0
    while argv[0].startswith("--"):
        if argv[0] == "--meet":
            meet = int(argv[1])
        elif argv[0] == "--beat":
            tracking.LEASE_RENEW_S = float(argv[1])
        argv = argv[2:]
    barrier, name, job_num, sweep_dir, *overrides = argv
    faulthandler.enable()  # as src/main.py: a native crash prints the Python stacks
    if meet:
        meet_after_the_first_look(barrier, job_num, meet)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    cfg = compose_config(*overrides)
    job = tracking.JobInfo(name=name, sweep_dir=sweep_dir, job_num=int(job_num))
    Path(f"{barrier}.ready.{job_num}").touch()
    while not Path(barrier).exists():
        time.sleep(0.005)
    print(f"released {time.time():.3f}", flush=True)
    try:
        run_id = runner.run(cfg, job)
    except tracking.LiveRunError as err:
        print(f"live: {err}", flush=True)
        return 2
    except KeyboardInterrupt as err:  # the runner's SIGTERM (ended the run KILLED first)
        print(f"terminated in {where(err)}", flush=True)
        signals.exit_now(130)  # as src/main.py
    print(f"run {run_id}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
