"""The iteration loop as a package of plain functions and one stateful loop.

* :mod:`~qmax.loop.settings`: the plain values the loop reads, built once from the config;
* :mod:`~qmax.loop.state`: the resume state and its serialisation;
* :mod:`~qmax.loop.modes`: the target modes as a table;
* :mod:`~qmax.loop.rows`: the fitted rows (logged or all actions) and the probe's;
* :mod:`~qmax.loop.learner`: the run's Q-networks and their fits;
* :mod:`~qmax.loop.diagnostics`: the per-iteration metrics;
* :mod:`~qmax.loop.loop`: :func:`run_loop`.
"""

from qmax.loop.loop import IterationResult, run_loop
from qmax.loop.settings import Settings
from qmax.loop.state import LoopState

__all__ = ["IterationResult", "LoopState", "Settings", "run_loop"]
