"""Typed exceptions of :mod:`linear_check`.

All derive from :class:`LinearCheckError`, a ``ValueError``: callers may catch the precise
class, the package's base class, or plain ``ValueError``. The package stands alone (numpy,
scipy, control); the ``kkl-casadi`` command treats these errors like its own
(``kkl_casadi.errors.USER_ERRORS``).
"""


class LinearCheckError(ValueError):
    """Base class of every input / solvability error raised by :mod:`linear_check`."""


class ShapeError(LinearCheckError):
    """A matrix has the wrong shape, is not square, or two matrices do not fit together."""


class NonFiniteError(LinearCheckError):
    """A matrix contains NaN or infinite entries."""


class NotSymmetricError(LinearCheckError):
    """A weight matrix is asymmetric beyond the roundoff tolerance (1e-12 relative)."""


class NotPositiveSemidefiniteError(LinearCheckError):
    """A matrix that must be positive semidefinite (the process weight Q) is not."""


class NotPositiveDefiniteError(LinearCheckError):
    """A matrix that must be positive definite (the measurement weight R) is not."""


class NotDetectableError(LinearCheckError):
    """(A, C) is not detectable: an unstable or marginal mode is invisible in y.

    No stabilizing filter exists (the Riccati equation has no stabilizing solution).
    """


class NotStabilizableError(LinearCheckError):
    """(A, Q^1/2) is not stabilizable: an unstable or marginal mode is not excited by noise."""


class InformationMatrixSingularError(LinearCheckError):
    """The filter covariance S is singular, so the information matrix P = S^-1 does not exist.

    This happens when a stable mode of A receives no process noise (CAREX example 1.2).
    """


class SylvesterNotUniqueError(LinearCheckError):
    """sigma(F) and sigma(A) intersect: the Sylvester equation TA = FT + GC has no unique T."""


class IllConditionedError(LinearCheckError):
    """A matrix that must be inverted (T, or [T N]) is numerically singular or ill-conditioned."""


class NotHurwitzError(LinearCheckError):
    """A matrix that must be Hurwitz (F, A - Psi C) has an eigenvalue with Re >= 0."""


class NotControllableError(LinearCheckError):
    """(F, G) is not controllable, so the KKL map T cannot be injective."""


class NotEquilibriumError(LinearCheckError):
    """``linearize_and_check`` was given a point where f(x_eq) is not (numerically) zero."""


class SystemFileError(LinearCheckError):
    """A SYSTEM.json file is missing, unreadable or lacks the required keys."""


__all__ = [
    "LinearCheckError", "ShapeError", "NonFiniteError", "NotSymmetricError",
    "NotPositiveSemidefiniteError", "NotPositiveDefiniteError", "NotDetectableError",
    "NotStabilizableError", "InformationMatrixSingularError", "SylvesterNotUniqueError",
    "IllConditionedError", "NotHurwitzError", "NotControllableError", "NotEquilibriumError",
    "SystemFileError",
]


class InconsistentObserverError(LinearCheckError):
    """(F, G, T, tau) is not a KKL observer of (A, C): FT != TA - GC or tau T != I."""


__all__ += ["InconsistentObserverError"]
