"""Deprecated since 0.2.0: ``kkl_casadi.deploy.errors``, now
:mod:`kkl_casadi.torch_to_casadi.errors`."""

from .._deprecation import warn_moved_module
from ..torch_to_casadi.errors import CompilerNotFoundError, DeployError  # noqa: F401

warn_moved_module("kkl_casadi.deploy.errors", "kkl_casadi.torch_to_casadi.errors")
