"""Argument checking shared by the :mod:`linear_check` modules (float64 throughout)."""

from __future__ import annotations

import numpy as np

from .errors import (NonFiniteError, NotPositiveDefiniteError, NotPositiveSemidefiniteError,
                     NotSymmetricError, ShapeError)

#: relative asymmetry accepted (and removed) in weight matrices; python-control's own check is
#: absolute at ~2e-16 and rejects harmless roundoff (python-control issue #1174).
SYMMETRY_RTOL = 1e-12
#: relative tolerance on negative eigenvalues of a PSD matrix.
PSD_RTOL = 1e-12


def as_matrix(M, name: str, *, shape: tuple | None = None) -> np.ndarray:
    """Return ``M`` as a finite 2-D float64 array (scalars become 1x1, vectors refused).

    Parameters
    ----------
    M : array_like
    name : str
        Used in error messages.
    shape : tuple of (int or None), optional
        Required shape; ``None`` entries are free.
    """
    try:
        arr = np.array(M, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a numeric matrix (nested lists), got {M!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise ShapeError(f"{name} must be a 2-D matrix, got an array of shape {arr.shape}; "
                         "write row vectors as [[...]] and column vectors as [[a], [b]]")
    if arr.size == 0:
        raise ShapeError(f"{name} is empty (shape {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} contains NaN or inf entries")
    if shape is not None:
        for want, got in zip(shape, arr.shape):
            if want is not None and want != got:
                raise ShapeError(f"{name} must have shape "
                                 f"{tuple('*' if s is None else s for s in shape)}, "
                                 f"got {arr.shape}")
    return arr


def square(M, name: str, n: int | None = None) -> np.ndarray:
    """:func:`as_matrix` and require a square ``n x n`` matrix."""
    arr = as_matrix(M, name)
    if arr.shape[0] != arr.shape[1]:
        raise ShapeError(f"{name} must be square, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ShapeError(f"{name} must be {n}x{n}, got {arr.shape}")
    return arr


def weight(M, name: str, n: int) -> np.ndarray:
    """A weight matrix: scalar ``q`` means ``q I_n``; otherwise square ``n x n``."""
    if isinstance(M, (int, float, np.integer, np.floating)):
        M = float(M) * np.eye(n)
    return square(M, name, n)


def symmetrized(M: np.ndarray, name: str, rtol: float = SYMMETRY_RTOL) -> np.ndarray:
    """Return ``(M + M^T)/2`` if ``||M - M^T||_F <= rtol ||M||_F``, else raise.

    Raises
    ------
    NotSymmetricError
        Asymmetry beyond roundoff.
    """
    asym = np.linalg.norm(M - M.T)
    scale = np.linalg.norm(M)
    if asym > rtol * max(scale, np.finfo(float).tiny):
        raise NotSymmetricError(
            f"{name} must be symmetric: ||{name} - {name}^T|| / ||{name}|| = "
            f"{asym / max(scale, np.finfo(float).tiny):.3e} > {rtol:.0e}; pass (M + M^T)/2 "
            "if the asymmetry is intended noise")
    return 0.5 * (M + M.T)


def psd(M: np.ndarray, name: str, rtol: float = PSD_RTOL) -> np.ndarray:
    """Check a symmetric matrix is positive semidefinite (eigenvalues >= -rtol * ||M||_2)."""
    w = np.linalg.eigvalsh(M)
    if w[0] < -rtol * max(abs(w[-1]), abs(w[0])):
        raise NotPositiveSemidefiniteError(
            f"{name} must be positive semidefinite; its smallest eigenvalue is {w[0]:.6g}")
    return M


def pd(M: np.ndarray, name: str, rtol: float = 1e-14) -> np.ndarray:
    """Check a symmetric matrix is positive definite (lambda_min > rtol * lambda_max)."""
    w = np.linalg.eigvalsh(M)
    if not w[0] > rtol * abs(w[-1]):
        raise NotPositiveDefiniteError(
            f"{name} must be positive definite; its smallest eigenvalue is {w[0]:.6g} "
            f"(largest {w[-1]:.6g})")
    return M


def rel(num: float, den: float) -> float:
    """``num / den`` with a guard against a zero denominator."""
    return float(num) / max(float(den), np.finfo(float).tiny)


def plant(A, C, Q, R) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate a plant ``(A, C, Q, R)``; return float64 copies with Q, R symmetrized.

    Raises
    ------
    ShapeError, NonFiniteError, NotSymmetricError, NotPositiveSemidefiniteError,
    NotPositiveDefiniteError
    """
    A = square(A, "A")
    n = A.shape[0]
    C = as_matrix(C, "C")
    if C.shape[1] != n:
        raise ShapeError(f"C must have {n} columns (A is {n}x{n}), got shape {C.shape}")
    ny = C.shape[0]
    Q = psd(symmetrized(weight(Q, "Q", n), "Q"), "Q")
    R = pd(symmetrized(weight(R, "R", ny), "R"), "R")
    return A, C, Q, R
