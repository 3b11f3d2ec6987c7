"""torch → CasADi → C: the trained observer back in CasADi, and in plain C.

==============  =============================================================================
module          what it provides
==============  =============================================================================
``functions``   :func:`to_casadi`: observer (``phi``, ``tau``, ``T``, ``step``) and ``P̂⁻¹`` as
                pure SX functions with every parameter baked in as a float64 constant
``files``       the exported files: :func:`save_function`, :func:`write_c_sources` (C sources
                and an example ``main``), :func:`build_c`, :func:`find_c_compiler`
``ekf``         :func:`ekf_step_function`: the sampled-data EKF's step (``ekf``: update with
                y_k, then the prediction); :func:`ekf_ct_step_function`: the continuous-time
                EKF's step (``ekf_ct``, Riccati update included); :func:`ukf_step_function`:
                the UKF's (``ukf``)
``rollout``     :func:`compiled`, :func:`compile_observers`: the evaluation's rollouts of a KKL
                observer, ``ekf``, ``ukf`` and ``ekf_ct`` with their sample step JIT-compiled
                to C
``errors``      :class:`DeployError`, :class:`CompilerNotFoundError`
==============  =============================================================================

A run folder is exported by :func:`kkl_casadi.job.export_run` (``kkl-casadi export``).
"""

from .ekf import ekf_ct_step_function, ekf_step_function, ukf_step_function
from .errors import CompilerNotFoundError, DeployError
from .files import build_c, find_c_compiler, save_function, write_c_sources
from .functions import info_inv_function, observer_functions, to_casadi
from .rollout import CompiledObserver, compile_observers, compiled

__all__ = ["CompiledObserver", "CompilerNotFoundError", "DeployError", "build_c",
           "compile_observers", "compiled", "ekf_ct_step_function", "ekf_step_function",
           "find_c_compiler", "info_inv_function", "observer_functions", "save_function",
           "to_casadi", "ukf_step_function", "write_c_sources"]
