"""Deprecated: ``kkl_casadi.deploy.ekf`` is :mod:`kkl_casadi.torch_to_casadi.ekf` since 0.2.0."""

from .._deprecation import warn_moved_module
from ..torch_to_casadi.ekf import *  # noqa: F401,F403
from ..torch_to_casadi.ekf import ekf_step_function  # noqa: F401

warn_moved_module("kkl_casadi.deploy.ekf", "kkl_casadi.torch_to_casadi.ekf")
