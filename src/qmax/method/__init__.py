"""The method's maths, hashed into the run identity: targets (Eq. 2, 5, 6), networks and their
activations, the optimiser, the fit with early stopping, the distilled policy, the evaluation and
the one compiled-or-torch choice (``backends``)."""

from __future__ import annotations
