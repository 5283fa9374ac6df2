"""The user's own logged data: an ``.npz`` file (``dataset=file``) or a local Minari dataset
(``dataset=minari``), checked before any run or cache exists.

The file schema (``N`` transitions, ``d`` state variables, ``A`` actions):

=================  ==========  =====================================================
array              shape       contents
=================  ==========  =====================================================
``s_t``            (N, d)      state (observation) before the step, float
``a_t``            (N,)        action, integer in ``[0, A)``
``r_t``            (N,)        reward of the step, float
``s_tp1``          (N, d)      state after the step, float
``terminal_t``     (N,)        bool: ``s_tp1`` is terminal (not set on a time-limit cut)
``episode_start``  (N,)        optional bool: the transition starts a logged episode
=================  ==========  =====================================================

Floats may be float32 or float64 (they are used as float64); every value must be finite.
Without ``episode_start`` the episode starts are inferred (:func:`qmax.data.episode_starts`).

A Minari dataset gives, per episode, ``observations (T+1, d)``, ``actions (T,)``, ``rewards``,
``terminations`` and ``truncations``; its transitions are ``s_t = observations[:-1]``,
``s_tp1 = observations[1:]``, ``terminal_t = terminations``, and each episode's first step
starts an episode. Minari is an optional dependency (``pip install 'qmax[minari]'``).

Every problem raises :class:`DatasetError`, whose message names the array and what is wrong.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import torch

from qmax.data import Transitions

log = logging.getLogger(__name__)

REQUIRED = ("s_t", "a_t", "r_t", "s_tp1", "terminal_t")
OPTIONAL = ("episode_start",)


class DatasetError(ValueError):
    """A user dataset that cannot be used; the message names the array and the problem."""


def _check(arrays: dict[str, np.ndarray], where: str, n_actions: int | None, min_rows: int) -> None:
    """Raise :class:`DatasetError` for the first problem of ``arrays`` (see the module doc)."""
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise DatasetError(
            f"{where}: missing array(s) {missing} (the schema: {', '.join(REQUIRED)}, "
            f"optional {', '.join(OPTIONAL)})"
        )
    s_t, s_tp1 = arrays["s_t"], arrays["s_tp1"]
    for k in ("s_t", "s_tp1"):
        a = arrays[k]
        if a.ndim != 2:
            raise DatasetError(f"{where}: array {k} has shape {a.shape}, expected (N, d)")
        if not np.issubdtype(a.dtype, np.floating):
            raise DatasetError(f"{where}: array {k} has dtype {a.dtype}, expected a float type")
    n = s_t.shape[0]
    if s_tp1.shape[1] != s_t.shape[1]:
        raise DatasetError(
            f"{where}: s_t and s_tp1 have different widths ({s_t.shape[1]} and "
            f"{s_tp1.shape[1]} state variables)"
        )
    for k in ("a_t", "r_t", "terminal_t", "s_tp1", *[o for o in OPTIONAL if o in arrays]):
        if arrays[k].shape[0] != n or (k != "s_tp1" and arrays[k].ndim != 1):
            want = "(N, d)" if k == "s_tp1" else "(N,)"
            raise DatasetError(
                f"{where}: array {k} has shape {arrays[k].shape}, expected {want} with N = {n} "
                "(the rows of s_t)"
            )
    if not np.issubdtype(arrays["a_t"].dtype, np.integer):
        raise DatasetError(f"{where}: array a_t has dtype {arrays['a_t'].dtype}, expected integers")
    if not np.issubdtype(arrays["r_t"].dtype, np.floating):
        raise DatasetError(f"{where}: array r_t has dtype {arrays['r_t'].dtype}, expected floats")
    for k in ("terminal_t", *[o for o in OPTIONAL if o in arrays]):
        if arrays[k].dtype != np.bool_:
            raise DatasetError(f"{where}: array {k} has dtype {arrays[k].dtype}, expected bool")
    for k in ("s_t", "r_t", "s_tp1"):
        bad = ~np.isfinite(arrays[k])
        if bad.any():
            row = int(np.argwhere(bad)[0][0])
            raise DatasetError(
                f"{where}: array {k} has {int(bad.sum())} non-finite value(s) (NaN or inf), "
                f"the first in row {row}"
            )
    a_t = arrays["a_t"]
    bad = (a_t < 0) if n_actions is None else (a_t < 0) | (a_t >= n_actions)
    if bad.any():
        row = int(np.argmax(bad))
        allowed = "[0, A)" if n_actions is None else f"[0, {n_actions})"
        raise DatasetError(
            f"{where}: array a_t has action {int(a_t[row])} in row {row}, outside {allowed} "
            f"({int(bad.sum())} such row(s))"
        )
    if n < min_rows:
        raise DatasetError(
            f"{where}: {n} transitions, fewer than the {min_rows} the fit needs "
            "(fit.batch_size, and at least 10)"
        )


def _to_transitions(arrays: dict[str, np.ndarray], limit: int | None) -> Transitions:
    """The arrays as float64 / int64 / bool tensors, the first ``limit`` rows (None: all)."""
    rows = slice(None, limit)

    def t(k: str, dtype) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(arrays[k][rows], dtype=dtype))

    start = t("episode_start", np.bool_) if "episode_start" in arrays else None
    if start is not None and len(start):
        start[0] = True  # the first transition always starts an episode
    return Transitions(
        s_t=t("s_t", np.float64),
        a_t=t("a_t", np.int64),
        r_t=t("r_t", np.float64),
        s_tp1=t("s_tp1", np.float64),
        terminal_t=t("terminal_t", np.bool_),
        episode_start=start,
    )


def digest(
    tr: Transitions, fields: tuple[str, ...] = (*REQUIRED, *OPTIONAL), *, named: bool = True
) -> str:
    """SHA-256 of the transitions' arrays ``fields``, in that order (an absent optional one is
    skipped), each array's bytes prefixed by its name when ``named``: part of a run's identity
    (same path, new data = new run). The learned model's cache key hashes the required arrays
    without names (:func:`qmax.models.learned.dataset_digest`, kept so that existing caches stay valid)."""
    h = hashlib.sha256()
    for k in fields:
        v = getattr(tr, k)
        if v is not None:
            h.update((k.encode() if named else b"") + v.contiguous().numpy().tobytes())
    return h.hexdigest()


def load_file(
    path: str | Path, *, n_actions: int | None, min_rows: int, limit: int | None = None
) -> Transitions:
    """The transitions of the ``.npz`` at ``path`` (schema: module docstring), checked.

    ``n_actions``: actions must lie in ``[0, n_actions)`` (None: any integer >= 0);
    ``min_rows``: the fewest transitions accepted; ``limit``: use only the first rows.
    """
    path = Path(path).expanduser()
    where = f"dataset.path={str(path)!r}"
    if not path.is_file():
        raise DatasetError(f"{where}: no such file")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: np.asarray(f[k]) for k in f.files}
    except Exception as err:  # a corrupt or non-npz file: name it
        raise DatasetError(f"{where}: not a readable .npz ({type(err).__name__}: {err})") from err
    _check(arrays, where, n_actions, min_rows)
    tr = _to_transitions(arrays, limit)
    log.info("dataset: %d transitions from %s", len(tr), path)
    return tr


def minari_arrays(dataset_id: str) -> tuple[dict[str, np.ndarray], int | None]:
    """The transitions of the local Minari dataset ``dataset_id`` as schema arrays, and the
    number of its discrete actions (None when the action space is not ``Discrete``)."""
    where = f"dataset.id={dataset_id!r}"
    try:
        import minari
    except ImportError as err:
        raise DatasetError(
            f"{where}: dataset=minari needs the optional package minari "
            "(pip install 'qmax[minari]')"
        ) from err
    try:
        ds = minari.load_dataset(dataset_id)
    except Exception as err:  # not in the local store, or unreadable
        local = sorted(minari.list_local_datasets())
        raise DatasetError(
            f"{where}: cannot load it from the local Minari store ({type(err).__name__}: {err}); "
            f"local datasets: {local or 'none'}"
        ) from err
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (*REQUIRED, *OPTIONAL)}
    for ep in ds.iterate_episodes():
        obs = np.asarray(ep.observations)
        if obs.ndim != 2:
            raise DatasetError(
                f"{where}: episode {ep.id} has observations of shape {obs.shape}; only flat "
                "Box observations (T+1, d) are supported"
            )
        t = len(ep.actions)
        parts["s_t"].append(obs[:-1])
        parts["s_tp1"].append(obs[1:])
        parts["a_t"].append(np.asarray(ep.actions).reshape(t))
        parts["r_t"].append(np.asarray(ep.rewards, dtype=np.float64))
        parts["terminal_t"].append(np.asarray(ep.terminations, dtype=bool))
        start = np.zeros(t, dtype=bool)
        start[:1] = True
        parts["episode_start"].append(start)
    if not parts["s_t"]:
        raise DatasetError(f"{where}: the dataset has no episodes")
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    space = ds.spec.action_space
    return arrays, int(space.n) if hasattr(space, "n") else None


def load_minari(
    dataset_id: str, *, n_actions: int | None, min_rows: int, limit: int | None = None
) -> Transitions:
    """The transitions of a local Minari dataset, checked like a file (module docstring).
    Its action space must be ``Discrete(A)``; ``n_actions`` (if given) must be ``A``."""
    where = f"dataset.id={dataset_id!r}"
    arrays, a = minari_arrays(dataset_id)
    if a is None:
        raise DatasetError(f"{where}: its action space is not Discrete (discrete actions only)")
    if n_actions is not None and n_actions != a:
        raise DatasetError(
            f"{where}: its action space has {a} actions, the run expects {n_actions}"
        )
    _check(arrays, where, a, min_rows)
    tr = _to_transitions(arrays, limit)
    log.info("dataset: %d transitions from Minari dataset %s", len(tr), dataset_id)
    return tr
