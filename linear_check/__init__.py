"""linear_check: the linear case of the contracting, locally optimal KKL theory, verified.

For ``x' = A x + w, y = C x + v`` with weights ``Q``, ``R`` (paper, Appendix A):

* :func:`solve_filter_are` -> ``(S, P, K_opt, poles)``: filter ARE (python-control), ``P = S^-1``;
* :func:`check` -> :class:`LinearCheckResult`: every identity as ``{value, tol, passed}``;
* :func:`linearize_and_check`: the same at an equilibrium of a ``kkl_casadi.SymbolicSystem``
  (the oracle of stage 1: ``P̂⁻¹(x_eq) == S``);
* :func:`lifted_observer`, :func:`transversal_injection`, :func:`transversal_leak`,
  :func:`kkl_error_covariance`: matched observers with nz > nx (oracle of stage 2);
* :func:`simulate_error_covariances`: Monte-Carlo confirmation.

Command line: ``python -m linear_check SYSTEM.json [SYSTEM.json ...] [--json] [--seed N]``
checks each file; exit status 0 iff every file met its expectation (every check passed,
unless the file declares ``"expect": "fail"``), 1 if one did not, 2 if one could not be
checked. Details of the output: :mod:`linear_check.__main__`; file keys:
:mod:`linear_check.system_file`.
"""

from .checks import (CHECK_NAMES, Check, LinearCheckResult, check, linearize_and_check,
                     require_unique_sylvester)
from .covariance import kkl_error_covariance, observer_error_covariance
from .errors import (IllConditionedError, InconsistentObserverError,
                     InformationMatrixSingularError, LinearCheckError, NonFiniteError,
                     NotControllableError, NotDetectableError, NotEquilibriumError,
                     NotHurwitzError, NotPositiveDefiniteError, NotPositiveSemidefiniteError,
                     NotStabilizableError, NotSymmetricError, ShapeError,
                     SylvesterNotUniqueError, SystemFileError)
from .latent import (LatentObserver, left_inverse, lifted_observer, random_transversal,
                     transversal_basis, transversal_injection, transversal_leak)
from .montecarlo import simulate_error_covariances
from .riccati import (FilterARE, filter_are_residual, info_are_residual,
                      lyapunov_identity_residual, solve_filter_are, solve_filter_are_hamiltonian,
                      solve_filter_are_scipy)
from .sylvester import (heuristic_observer, heuristic_poles, intertwiner,
                        matched_square_observer, poles_to_real_matrix, random_well_conditioned,
                        shared_eigenvalues, solve_kkl_sylvester, sylvester_residual)
from .system_file import Outcome, SystemFile, load_system, read_system

__all__ = [
    "CHECK_NAMES", "Check", "LinearCheckResult", "check", "linearize_and_check",
    "require_unique_sylvester", "Outcome", "SystemFile", "load_system", "read_system",
    "kkl_error_covariance", "observer_error_covariance",
    "LatentObserver", "left_inverse", "lifted_observer", "random_transversal",
    "transversal_basis", "transversal_injection", "transversal_leak",
    "simulate_error_covariances",
    "FilterARE", "filter_are_residual", "info_are_residual", "lyapunov_identity_residual",
    "solve_filter_are", "solve_filter_are_hamiltonian", "solve_filter_are_scipy",
    "heuristic_observer", "heuristic_poles", "intertwiner", "matched_square_observer",
    "poles_to_real_matrix", "random_well_conditioned", "shared_eigenvalues",
    "solve_kkl_sylvester", "sylvester_residual",
    "IllConditionedError", "InconsistentObserverError", "InformationMatrixSingularError",
    "LinearCheckError", "NonFiniteError", "NotControllableError", "NotDetectableError",
    "NotEquilibriumError", "NotHurwitzError", "NotPositiveDefiniteError",
    "NotPositiveSemidefiniteError", "NotStabilizableError", "NotSymmetricError", "ShapeError",
    "SylvesterNotUniqueError", "SystemFileError",
]
