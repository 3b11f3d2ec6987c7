"""Deprecated: ``kkl_casadi.export.translate`` is :mod:`kkl_casadi.casadi_to_torch.generate`."""

from .._deprecation import warn_moved_module
from ..casadi_to_torch.generate import *  # noqa: F401,F403
from ..casadi_to_torch.generate import TorchFunction, to_torch  # noqa: F401

warn_moved_module("kkl_casadi.export.translate", "kkl_casadi.casadi_to_torch.generate")
