"""Deprecated since 0.2.0: ``kkl_casadi.deploy.export``, now
:mod:`kkl_casadi.torch_to_casadi.files`."""

from .._deprecation import warn_moved_module
from ..job.export import export_run  # noqa: F401
from ..torch_to_casadi.files import *  # noqa: F401,F403
from ..torch_to_casadi.files import (BUILD_CMD, C_BASENAME, FORMAT, FUNCTION_PREFIX,  # noqa: F401
                                     build_c, find_c_compiler, save_function,
                                     write_c_sources)

warn_moved_module("kkl_casadi.deploy.export", "kkl_casadi.torch_to_casadi.files")
