"""Deprecated: ``kkl_casadi.export.ops`` is :mod:`kkl_casadi.casadi_to_torch.ops`."""

from .._deprecation import warn_moved_module
from ..casadi_to_torch.ops import *  # noqa: F401,F403
from ..casadi_to_torch.ops import OPS  # noqa: F401

warn_moved_module("kkl_casadi.export.ops", "kkl_casadi.casadi_to_torch.ops")
