"""Atomic file output and self-describing checkpoints.

Every file the toolkit writes goes through :func:`atomic_write_bytes` (write to a temporary
file in the same directory, ``fsync``, ``os.replace``), so an interrupted run never leaves a
half-written file behind.  Checkpoints are plain dicts of tensors and JSON-able metadata, saved
with ``torch.save`` and loaded with ``torch.load(..., weights_only=True)`` only.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from .errors import CheckpointError

FORMAT = "kkl-casadi/1"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + ``os.replace``)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"cannot write {path}: it is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return _jsonable(obj.detach().cpu().numpy())
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating,)):
        obj = float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, float) and not np.isfinite(obj):
        return None  # JSON has no NaN/inf; null is explicit
    return obj


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically. NaN/inf become ``null``."""
    text = json.dumps(_jsonable(obj), indent=2, sort_keys=False, allow_nan=False)
    return atomic_write_bytes(path, (text + "\n").encode())


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def save_checkpoint(path: str | os.PathLike, kind: str, meta: Mapping[str, Any],
                    state: Mapping[str, Any]) -> Path:
    """Save a checkpoint ``{"format", "kind", "meta", "state"}`` atomically.

    ``meta`` must be JSON-able (it is stored as a JSON string so that ``weights_only`` loading
    accepts it); ``state`` may hold tensors, nested dicts/lists of tensors and plain numbers.
    """
    payload = {"format": FORMAT, "kind": kind, "meta": json.dumps(_jsonable(meta)),
               "state": dict(state)}
    buf = io.BytesIO()
    torch.save(payload, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, kind: str,
                    expect: Mapping[str, Any] | None = None,
                    map_location: str | torch.device = "cpu") -> tuple[dict, dict]:
    """Load a checkpoint written by :func:`save_checkpoint` and check what it is.

    Parameters
    ----------
    path : path-like
        The checkpoint file.
    kind : str
        The expected ``kind`` (e.g. ``"info_inv"``); any other kind is refused.
    expect : mapping, optional
        Metadata entries that must match exactly (e.g. the system fingerprint, Q, R).

    Returns
    -------
    meta, state : dict, dict

    Raises
    ------
    CheckpointError
        Missing, corrupt, foreign or mismatched file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # corrupt, truncated, or pickled objects refused by weights_only
        raise CheckpointError(f"{path} is not a readable kkl-casadi checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a kkl-casadi checkpoint (format tag missing)")
    if payload.get("kind") != kind:
        raise CheckpointError(
            f"{path} holds a {payload.get('kind')!r} checkpoint, expected {kind!r}")
    meta = json.loads(payload["meta"])
    for key, want in (expect or {}).items():
        have = meta.get(key)
        if _jsonable(want) != have:
            raise CheckpointError(
                f"{path} was made for {key}={have!r}, but this run has {key}={_jsonable(want)!r}; "
                "use another --out directory or retrain")
    return meta, payload["state"]
