"""A Slurm job requeued, as the ``submitit_slurm`` launcher sees it.

Slurm requeues a job whose node stopped responding (``JobRequeue=1``), and ``scontrol requeue``
requeues one on request; the run continues from its checkpoint (``resume=wait``). The launcher
(submitit) polls ``sacct`` and counts every state but a few (``PENDING``, ``RUNNING``,
``REQUEUED``, ..) as final. But for a moment after a node failure, ``sacct`` shows the stopped
record (``NODE_FAIL``) before the requeued one (``PENDING``, then ``RUNNING``) appears. A poll
that lands in that window ended the whole sweep with ``UncompletedJobError ... (state:
NODE_FAIL)`` while Slurm still ran the job (seen in CI in ``tests/test_nodeloss.py``). Other ended
states are held the same way, since nothing in ``sacct`` says whether a requeued record follows.

(A ``FAILED`` job, exit code 1, seen after ``scontrol requeue`` in ``tests/test_slurm.py`` was no
such window: the test restarted the job within the second of the requeue, Slurm refused its
revoked credential and the job ended for good. The test now waits a few seconds.)

:func:`install` makes the launcher wait instead: a job that has not written its result counts as
ended in such a state only once the polls have shown it for :data:`NODE_FAIL_GRACE_S`. A job whose
Python code raised has written its result (the exception) and is reported at once, as before; a
job Slurm does not requeue (killed, cancelled, out of memory) ends the sweep that much later; one
it does is followed to its end. :class:`RequeueAware` (a Hydra callback,
``hydra.callbacks`` in ``conf/config.yaml``) installs it in the sweep's process before the launcher
starts, for the submitit launchers only.
"""

from __future__ import annotations

from typing import Any

from hydra.experimental.callback import Callback

NODE_FAIL_GRACE_S = 120.0  # >> the ~2 s before sacct shows the requeued record; two slow polls
FINAL_AT_ONCE = ("COMPLETED",)  # the one final state that no requeue follows


def node_fail_is_final(first_seen: float, polled: float, grace_s: float) -> bool:
    """Whether an ended state (``NODE_FAIL``, ``FAILED``, ..) first seen at the poll of time
    ``first_seen`` is final at the poll of time ``polled``: it has lasted ``polled - first_seen
    >= grace_s``."""
    return polled - first_seen >= grace_s


def install() -> None:
    """Make submitit's Slurm watcher hold an ended state other than ``COMPLETED`` as not final for
    the grace period (idempotent). A job with a result is done before the watcher is asked
    (``Job.done`` looks for the result file first)."""
    try:
        from submitit.slurm.slurm import SlurmInfoWatcher
    except ImportError:  # the slurm extra is not installed: no launcher to mend
        return
    if getattr(SlurmInfoWatcher, "_qmax_requeue_aware", False):
        return
    is_done = SlurmInfoWatcher.is_done

    def requeue_aware_is_done(self, job_id: str, mode: str = "standard") -> bool:
        if not is_done(self, job_id, mode=mode):
            getattr(self, "_qmax_node_fail", {}).pop(job_id, None)  # requeued: a new window
            return False
        if self.get_state(job_id, mode="cache").upper().startswith(FINAL_AT_ONCE):
            return True
        seen = self.__dict__.setdefault("_qmax_node_fail", {})
        polled = self._last_status_check  # the time of the sacct answer that said NODE_FAIL
        return node_fail_is_final(seen.setdefault(job_id, polled), polled, NODE_FAIL_GRACE_S)

    SlurmInfoWatcher.is_done = requeue_aware_is_done
    SlurmInfoWatcher._qmax_requeue_aware = True


class RequeueAware(Callback):
    """At a multirun's start, :func:`install` when the launcher is one of submitit's (its
    ``_target_`` names ``hydra_submitit_launcher``); any other launcher is left as it is."""

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        if "submitit" in str(config.hydra.launcher.get("_target_", "")):
            install()
