"""kkl-casadi: contracting, locally optimal KKL observers from CasADi models.

Public API (DESIGN.md contracts): :func:`to_torch`, :class:`SymbolicSystem`,
:mod:`kkl_casadi.systems`, :func:`load_info_inv`, :class:`NodeREN`.
"""

from __future__ import annotations

__version__ = "0.1.0"

from . import errors  # noqa: F401
from .export import to_torch  # noqa: F401
from .symbolic import SymbolicSystem  # noqa: F401
from . import systems  # noqa: F401,E402


def __getattr__(name):
    # Learning stages import torch-heavy modules; load them on first use.
    if name == "load_info_inv":
        from .info import load_info_inv
        return load_info_inv
    if name == "NodeREN":
        from .noderen import NodeREN
        return NodeREN
    raise AttributeError(f"module 'kkl_casadi' has no attribute {name!r}")
