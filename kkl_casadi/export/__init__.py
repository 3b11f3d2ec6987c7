"""Deprecated: ``kkl_casadi.export`` is :mod:`kkl_casadi.casadi_to_torch` since 0.2.0."""

from .._deprecation import warn_moved_module
from ..casadi_to_torch import *  # noqa: F401,F403
from ..casadi_to_torch import __all__  # noqa: F401

warn_moved_module("kkl_casadi.export", "kkl_casadi.casadi_to_torch")
