"""Deprecated since 0.2.0: ``kkl_casadi.deploy.translate``, now
:mod:`kkl_casadi.torch_to_casadi.functions`."""

from .._deprecation import warn_moved_module
from ..torch_to_casadi.functions import *  # noqa: F401,F403
from ..torch_to_casadi.functions import info_inv_function, observer_functions, to_casadi  # noqa: F401

warn_moved_module("kkl_casadi.deploy.translate", "kkl_casadi.torch_to_casadi.functions")
