"""Deprecation warnings of renamed names (each said once per process; CHANGELOG.md lists them)."""

from __future__ import annotations

import warnings

#: the version in which every name deprecated in 0.2.0 stops working
REMOVED_IN = "0.3.0"

_said: set[str] = set()


def warn_once(key: str, message: str, stacklevel: int = 3) -> None:
    """A :class:`DeprecationWarning` with ``message``, the first time ``key`` is seen."""
    if key in _said:
        return
    _said.add(key)
    warnings.warn(f"{message} (it stops working in kkl-casadi {REMOVED_IN})", DeprecationWarning,
                  stacklevel=stacklevel + 1)


def warn_renamed_keyword(old: str, new: str, function: str) -> None:
    """``function(old=...)`` is spelled ``function(new=...)`` since 0.2.0."""
    warn_once(f"kw:{function}:{old}", f"{function}({old}=...) is spelled {function}({new}=...) "
              "since kkl-casadi 0.2.0", stacklevel=4)


def warn_moved_module(old: str, new: str) -> None:
    """The module ``old`` moved to ``new`` in 0.2.0 (a shim re-exports it)."""
    warn_once(f"mod:{old}", f"{old} moved to {new} in kkl-casadi 0.2.0; import {new}",
              stacklevel=5)
