"""Checked file caches: a payload file and a JSON sidecar holding its metadata and SHA-256
(the dataset, a controller's data and a fitted learned model use :func:`load_or_build`).

A cache entry is used only when the sidecar's metadata matches the request and the payload's
checksum matches the sidecar; otherwise the caller rebuilds it and logs :func:`problem`'s reason.
Writes are atomic (temporary file, then ``os.replace``), so a concurrent reader sees the old or
the new file, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

NO_CACHE = "no cache yet"
T = TypeVar("T")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def problem(payload: Path, meta_path: Path, expected: dict) -> str | None:
    """Why the entry cannot be used (:data:`NO_CACHE` when it does not exist), or None."""
    if not payload.exists() or not meta_path.exists():
        return NO_CACHE
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as err:
        return f"metadata {meta_path} is unreadable ({err})"
    if not isinstance(meta, dict) or not isinstance(meta.get("metadata"), dict):
        return f"metadata {meta_path} is not a JSON object with a 'metadata' object"
    stored = meta["metadata"]
    differing = sorted(k for k in expected if stored.get(k) != expected[k])
    if differing:
        got = {k: stored.get(k) for k in differing}
        want = {k: expected[k] for k in differing}
        return f"metadata differs in {differing}: cache has {got}, request is {want}"
    if sha256(payload) != meta.get("sha256"):
        return f"checksum of {payload} does not match its metadata (corrupt or edited file)"
    return None


def write(payload: Path, meta_path: Path, metadata: dict, save: Callable[[Path], None]) -> None:
    """``save(tmp)`` the payload, then move it and its sidecar into place atomically."""
    payload.parent.mkdir(parents=True, exist_ok=True)
    # Keep the suffix last: np.savez appends ".npz" to a name without it.
    tmp = payload.with_name(f"{payload.name}.tmp{os.getpid()}{payload.suffix}")
    save(tmp)
    digest = sha256(tmp)
    os.replace(tmp, payload)
    tmp_meta = meta_path.with_name(f"{meta_path.name}.tmp{os.getpid()}")
    tmp_meta.write_text(json.dumps({"metadata": metadata, "sha256": digest}, indent=2))
    os.replace(tmp_meta, meta_path)


def load_or_build(
    payload: Path,
    meta_path: Path,
    expected: dict,
    *,
    read: Callable[[Path], tuple[T | None, str | None]],
    build: Callable[[], T],
    save: Callable[[T, Path], None],
    what: str,
    logger: logging.Logger,
    building: str | None = None,
) -> tuple[T, bool]:
    """The one load-or-rebuild of a checked cache entry: ``(value, from_cache)``.

    The entry is used when its metadata match ``expected``, its checksum holds and
    ``read(payload)`` gives ``(value, None)``; ``read`` may refuse it with ``(None, reason)``,
    and any exception it raises means unreadable. Otherwise ``build()`` makes the value anew,
    ``save(value, tmp)`` writes it (atomically, :func:`write`), and ``logger`` says why
    (``what: rebuilding PAYLOAD because REASON``) or, for a first build, ``building``.
    """
    reason = problem(payload, meta_path, expected)
    if reason is None:
        try:
            value, reason = read(payload)
        except Exception as err:  # any unreadable content means: rebuild
            value, reason = None, f"cache {payload} is unreadable ({type(err).__name__}: {err})"
        if reason is None:
            logger.info("%s: using cache %s", what, payload)
            return value, True
    if reason != NO_CACHE:
        logger.warning("%s: rebuilding %s because %s", what, payload, reason)
    elif building is not None:
        logger.info("%s: %s", what, building)
    value = build()
    write(payload, meta_path, expected, lambda tmp: save(value, tmp))
    return value, False
