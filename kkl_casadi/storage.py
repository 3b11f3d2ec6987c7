"""Atomic file output and self-describing checkpoints.

Every file the toolkit writes goes through :func:`atomic_write_bytes` (write to a temporary
file in the same directory, ``fsync``, ``os.replace``), so an interrupted run never leaves a
half-written file behind.  A command's output folder is made by :func:`output_dir`: a path that
cannot be a folder is refused in one line before anything is written, and the folders it made
are removed again when the command fails before writing a file into them.

Checkpoints are plain dicts of tensors and JSON-able metadata, saved
with ``torch.save`` and loaded with ``torch.load(..., weights_only=True)`` only.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from .errors import CheckpointError, ConfigError, KKLError

FORMAT = "kkl-casadi/1"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + ``os.replace``)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"cannot write {path}: it is a directory")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # a parent that is a file, a read-only or vanished folder
        raise ConfigError(f"cannot write {path} ({_reason(exc)}); choose an output folder you "
                          "can write") from exc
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


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _first_existing(path: Path) -> tuple[Path, list[Path]]:
    """The nearest ancestor of ``path`` (or ``path``) that exists, and the missing folders
    below it, outermost first."""
    missing = []
    p = path
    while True:
        try:
            if p.exists() or p.is_symlink():
                break
        except OSError:  # a folder that cannot be searched: treat it as the one that exists
            break
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    return p, missing[::-1]


def check_output_dir(path: str | os.PathLike, flag: str = "--out",
                     error: type[KKLError] = ConfigError) -> None:
    """Refuse, as ``error`` naming ``flag`` and the path, an output folder that cannot be made
    or written: a file, a path under a file, a folder without write permission.  Writes
    nothing."""
    path = Path(path)
    top, missing = _first_existing(path)
    if not missing:
        if not path.is_dir():
            raise error(f"{flag} {path} exists and is a file; give a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise error(f"cannot write into {flag} {path} (permission denied); choose a folder "
                        "you can write")
        return
    if not top.is_dir():
        raise error(f"cannot make {flag} {path}: {top} is a file, not a folder; give a path "
                    "whose parents are folders")
    if not os.access(top, os.W_OK | os.X_OK):
        raise error(f"cannot make {flag} {path}: {top} is not writable (permission denied); "
                    "choose a folder you can write")


def make_output_dir(path: str | os.PathLike, flag: str = "--out",
                    error: type[KKLError] = ConfigError) -> list[Path]:
    """Make the folder ``path`` and its missing parents (:func:`check_output_dir` first);
    returns the folders made, outermost first.  A folder that cannot be made is ``error``
    (one line naming the path), with nothing left behind."""
    path = Path(path)
    check_output_dir(path, flag, error)
    _, missing = _first_existing(path)
    made: list[Path] = []
    try:
        for p in missing:
            try:
                p.mkdir()
            except FileExistsError:
                if p.is_dir():  # made meanwhile by another process (the seeds of a sweep)
                    continue
                raise
            made.append(p)
    except OSError as exc:
        for p in reversed(made):
            with contextlib.suppress(OSError):
                p.rmdir()
        what = ("its parent does not accept new folders"
                if exc.errno in (errno.ENOENT, errno.EROFS, errno.EPERM, errno.EACCES)
                else "")
        reason = _reason(exc) + (f": {what}" if what else "")
        raise error(f"cannot make {flag} {path} ({reason}); choose a folder you can "
                    "write") from None
    return made


def remove_empty_dirs(top: str | os.PathLike) -> None:
    """Remove ``top`` and the folders under it that hold no file (deepest first)."""
    top = Path(top)
    if not top.is_dir() or top.is_symlink():
        return
    for root, _, files in os.walk(top, topdown=False):
        if not files:
            with contextlib.suppress(OSError):  # not empty (a file or a kept folder below)
                os.rmdir(root)


@contextlib.contextmanager
def removed_if_left_empty(path: str | os.PathLike):
    """``with removed_if_left_empty(out):`` a command that makes the folder ``out`` and
    writes into it: if it fails (an exception, Ctrl-C) before a file is written there, the
    folders that did not exist on entry are removed again (those that existed never are)."""
    _, missing = _first_existing(Path(path))
    try:
        yield
    except BaseException:
        if missing:
            remove_empty_dirs(missing[0])
        raise


@contextlib.contextmanager
def output_dir(path: str | os.PathLike, flag: str = "--out",
               error: type[KKLError] = ConfigError):
    """``with output_dir(out) as out:`` the command that writes into ``out``.

    The folder is made first (:func:`make_output_dir`: refused in one line, before any write,
    when it cannot be made); if the command then fails before it wrote a file there, the
    folders made here are removed again (:func:`removed_if_left_empty`), so a failed command
    leaves no empty folder behind."""
    path = Path(path)
    with removed_if_left_empty(path):
        make_output_dir(path, flag, error)
        yield path


def checkpoint_kind(path: str | os.PathLike) -> str | None:
    """The ``kind`` a checkpoint written by :func:`save_checkpoint` records (None for a file
    that is not one; :func:`load_checkpoint` then says why)."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception:   # unreadable: the loader that follows gives the message
        return None
    return payload.get("kind") if isinstance(payload, dict) else None


def checkpoint_meta(path: str | os.PathLike, kind: str) -> dict:
    """The metadata of the checkpoint ``path`` of ``kind`` (refused as by
    :func:`load_checkpoint`)."""
    return load_checkpoint(path, kind)[0]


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
