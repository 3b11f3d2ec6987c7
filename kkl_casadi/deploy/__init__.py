"""Deprecated: ``kkl_casadi.deploy`` is :mod:`kkl_casadi.torch_to_casadi` since 0.2.0."""

from .._deprecation import warn_moved_module
from ..torch_to_casadi import *  # noqa: F401,F403
from ..torch_to_casadi import __all__ as _all
from ..job.export import export_run  # noqa: F401

__all__ = [*_all, "export_run"]

warn_moved_module("kkl_casadi.deploy", "kkl_casadi.torch_to_casadi")
