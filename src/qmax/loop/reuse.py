"""What an iteration may take from the previous one without computing it again: everything that
depends only on the acting policy, when the policy is the previous one to the bit.

On a deterministic rollout model (:attr:`qmax.method.rollout.RolloutModel.deterministic`: the
equations, a learned ensemble's mean) the same policy from the same start states walks the same
paths, so its rollout values, episodes, evaluation and model checks are the previous
iteration's, bit for bit. This happens whenever a fit keeps its warm start (its targets did not
move: max mode's running max at a fixed point, a distilled policy refitted to the same best
actions). A floored rollout (max mode's early stop, :func:`qmax.method.backends.rollout_values`)
may be taken over only where the floor has not fallen: a row stopped below the old floor is
below the new one too, and a row that the new floor would stop ends at the same running max
either way (``max(m, v) = m``). Pure functions; the loop holds the state.
"""

from __future__ import annotations

import hashlib

import torch


def policy_digest(net) -> str:
    """SHA-256 of a policy network's parameters and buffers (names, shapes, dtypes, bytes)."""
    h = hashlib.sha256()
    for name, t in sorted(net.state_dict().items()):
        t = t.detach().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def floor_kept(before: torch.Tensor | None, now: torch.Tensor | None) -> bool:
    """Whether rollout values computed under the floor ``before`` are exact under ``now``: no
    floor before (exact values), or a floor now at least as high on every row."""
    if before is None:
        return True
    if now is None:
        return False
    return bool((now >= before).all())


class Walked:
    """The previous iteration's policy digest and what depended on its policy alone (the loop's
    state of this module): :meth:`start` each iteration, :meth:`once` for each result."""

    def __init__(self) -> None:
        self.digest: str | None = None
        self.results: dict[str, tuple[object, torch.Tensor | None]] = {}
        self._next: tuple[str | None, dict] = (None, {})
        self.same = False

    def start(self, digest: str | None) -> bool:
        """A new iteration of the policy of ``digest`` (None: never the same, e.g. a model with
        draws); whether it is the previous iteration's policy."""
        self.results, self.digest = self._next[1], self._next[0]
        self.same = digest is not None and digest == self.digest
        self._next = (digest, {})
        return self.same

    def once(self, name: str, compute, *args, floor: torch.Tensor | None = None):
        """``compute(*args)``, or the previous iteration's result ``name`` where the policy is
        the same and the floor it was computed under has not fallen (:func:`floor_kept`)."""
        if self.same and name in self.results and floor_kept(self.results[name][1], floor):
            result = self.results[name][0]
        else:
            result = compute(*args)
        self._next[1][name] = (result, floor)
        return result
