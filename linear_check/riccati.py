r"""Filter and information-form algebraic Riccati equations (paper, Appendix A).

For the linear plant :math:`\dot x = Ax + w,\ y = Cx + v` with process weight (noise
intensity) :math:`\mathbf Q \succeq 0` and measurement weight :math:`\mathbf R \succ 0`:

* filter ARE (covariance form), solved with python-control ``lqe`` and cross-checked with
  ``scipy.linalg.solve_continuous_are``:

  .. math:: AS + SA^\top + \mathbf Q - SC^\top\mathbf R^{-1}CS = 0,\qquad A - K_{opt}C
            \text{ Hurwitz};

* information form (the paper's eq:PDRE with :math:`\mathcal L_f P = 0`), :math:`P = S^{-1}`:

  .. math:: PA + A^\top P + P\mathbf Q P - C^\top\mathbf R^{-1}C = 0;

* optimal gain :math:`K_{opt} = P^{-1}C^\top\mathbf R^{-1} = SC^\top\mathbf R^{-1}`;

* Lyapunov identity of the optimal error dynamics
  :math:`(A-K_{opt}C)^\top P + P(A-K_{opt}C) + P\mathbf QP + C^\top\mathbf R^{-1}C = 0`.

The information form is sign-indefinite; handing it to a CARE solver returns its
anti-stabilizing solution, so ``P`` is always formed as ``S^{-1}``.
"""

from __future__ import annotations

from typing import NamedTuple

import control
import numpy as np
import scipy.linalg as sla

from . import _validate as V
from .errors import (InformationMatrixSingularError, LinearCheckError, NotDetectableError,
                     NotStabilizableError)

#: lambda_min(S) / lambda_max(S) below which S counts as singular (P = S^-1 does not exist).
SINGULAR_RTOL = 1e-10
#: relative size of sigma_min([A - lambda I; C]) under which a PBH rank test fails.
PBH_RTOL = 1e-8


class FilterARE(NamedTuple):
    """Solution of the filter ARE: ``S`` covariance, ``P = S^-1`` information matrix,
    ``K_opt = S C^T R^-1`` and ``poles`` = eigenvalues of ``A - K_opt C`` (sorted)."""

    S: np.ndarray
    P: np.ndarray
    K_opt: np.ndarray
    poles: np.ndarray


def sqrtm_psd(Q: np.ndarray) -> np.ndarray:
    """Symmetric square root of a PSD matrix (negative roundoff eigenvalues clipped)."""
    w, U = np.linalg.eigh(0.5 * (Q + Q.T))
    return (U * np.sqrt(np.clip(w, 0.0, None))) @ U.T


def _pbh_defects(A: np.ndarray, B: np.ndarray, *, stack: str) -> list[complex]:
    """Eigenvalues of A with Re >= 0 (marginal included) that fail the PBH rank test.

    ``stack='rows'`` tests rank [A - lambda I; B] (observability), ``'cols'`` tests
    rank [A - lambda I, B] (controllability).
    """
    n = A.shape[0]
    scale = max(1.0, np.linalg.norm(A, 2), np.linalg.norm(B, 2))
    bad = []
    for lam in np.linalg.eigvals(A):
        if lam.real < -PBH_RTOL * scale:
            continue
        Al = A - lam * np.eye(n)
        M = np.vstack([Al, B]) if stack == "rows" else np.hstack([Al, B])
        smin = np.linalg.svd(M, compute_uv=False)[-1] if min(M.shape) >= n else 0.0
        if smin <= PBH_RTOL * scale:
            bad.append(complex(lam))
    return bad


def check_detectable(A: np.ndarray, C: np.ndarray) -> None:
    """Raise :class:`NotDetectableError` unless every mode of A with Re >= 0 is seen by C.

    PBH test: ``rank [A - lambda I; C] = n`` for each eigenvalue with Re lambda >= 0.
    """
    bad = _pbh_defects(A, C, stack="rows")
    if bad:
        raise NotDetectableError(
            f"(A, C) is not detectable: the mode(s) {_fmt(bad)} of A with Re >= 0 are "
            "unobservable from y, so no stabilizing filter (and no finite information "
            "matrix) exists; measure that mode or change the equilibrium")


def check_stabilizable(A: np.ndarray, Q: np.ndarray) -> None:
    """Raise :class:`NotStabilizableError` unless (A, Q^1/2) is stabilizable (PBH test)."""
    bad = _pbh_defects(A, sqrtm_psd(Q), stack="cols")
    if bad:
        raise NotStabilizableError(
            f"(A, Q^1/2) is not stabilizable: the mode(s) {_fmt(bad)} of A with Re >= 0 "
            "receive no process noise; the filter Riccati equation then has no stabilizing "
            "positive solution. Add process noise Q on that mode")


def _fmt(vals) -> str:
    return ", ".join(f"{v.real:.4g}{v.imag:+.4g}j" if abs(v.imag) > 0 else f"{v.real:.4g}"
                     for v in vals)


def solve_filter_are(A, C, Q, R) -> FilterARE:
    r"""Solve the filter ARE with python-control and form the information matrix.

    Solves :math:`AS + SA^\top + \mathbf Q - SC^\top\mathbf R^{-1}CS = 0` for the stabilizing
    :math:`S \succ 0` (``control.lqe(A, I, C, Q, R)``), then :math:`P = S^{-1}`,
    :math:`K_{opt} = P^{-1}C^\top\mathbf R^{-1}` (Appendix A).

    Parameters
    ----------
    A : (nx, nx) array_like
    C : (ny, nx) array_like
    Q : (nx, nx) array_like or float
        Process weight, symmetric PSD (a scalar q means q I).
    R : (ny, ny) array_like or float
        Measurement weight, symmetric PD.

    Returns
    -------
    FilterARE
        ``(S, P, K_opt, poles)``; ``poles`` are the eigenvalues of ``A - K_opt C``.

    Raises
    ------
    ShapeError, NotSymmetricError, NotPositiveSemidefiniteError, NotPositiveDefiniteError
        Bad input.
    NotDetectableError, NotStabilizableError
        No stabilizing solution.
    InformationMatrixSingularError
        ``S`` is singular (a stable mode without process noise), so ``P`` does not exist.
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    check_detectable(A, C)
    check_stabilizable(A, Q)
    n = A.shape[0]
    try:
        L, S, _ = control.lqe(A, np.eye(n), C, Q, R)
    except Exception as exc:  # pragma: no cover - guarded by the PBH tests above
        raise LinearCheckError(f"python-control lqe failed on this plant: {exc}") from exc
    S = 0.5 * (np.asarray(S, dtype=float) + np.asarray(S, dtype=float).T)
    w = np.linalg.eigvalsh(S)
    if not w[0] > SINGULAR_RTOL * w[-1]:
        raise InformationMatrixSingularError(
            f"the filter covariance S is singular or numerically so (eigenvalues {w[0]:.3e} "
            f"... {w[-1]:.3e}, ratio below {SINGULAR_RTOL:.0e}): a stable mode of A receives "
            "no process noise (S singular) or a mode is barely observable (S huge), so the "
            "information matrix P = S^-1 does not exist or is meaningless. Give Q full rank "
            "on the stable modes / measure the weak mode, or work with S instead of P")
    P = sla.cho_solve(sla.cho_factor(S), np.eye(n))
    P = 0.5 * (P + P.T)
    K = np.asarray(L, dtype=float)
    return FilterARE(S, P, K, sorted_eigs(A - K @ C))


def solve_filter_are_scipy(A, C, Q, R) -> tuple[np.ndarray, np.ndarray]:
    """Independent solution ``(S, K_opt)`` of the filter ARE with
    ``scipy.linalg.solve_continuous_are(A^T, C^T, Q, R)`` (the dual regulator problem)."""
    A, C, Q, R = V.plant(A, C, Q, R)
    S = sla.solve_continuous_are(A.T, C.T, Q, R)
    S = 0.5 * (S + S.T)
    return S, S @ C.T @ np.linalg.inv(R)


def solve_filter_are_hamiltonian(A, C, Q, R) -> tuple[np.ndarray, np.ndarray]:
    r"""Third, solver-independent solution ``(S, K_opt)`` from the Hamiltonian matrix.

    The stabilizing :math:`S` spans the stable invariant subspace
    :math:`\operatorname{range}[U_1; U_2]` of
    :math:`H = \begin{bmatrix} A^\top & -C^\top\mathbf R^{-1}C \\ -\mathbf Q & -A
    \end{bmatrix}` (ordered real Schur form), :math:`S = U_2U_1^{-1}`. Without slycot,
    python-control's ``lqe`` calls scipy's CARE solver itself, so this is the check that does
    not share code with it.
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    n = A.shape[0]
    Ri = np.linalg.inv(R)
    H = np.block([[A.T, -C.T @ Ri @ C], [-Q, -A]])
    _, U, sdim = sla.schur(H, output="real", sort="lhp")
    if sdim != n:
        raise NotDetectableError(f"the Hamiltonian has {sdim} stable eigenvalues instead of {n}: "
                                 "no stabilizing solution (imaginary-axis modes)")
    U1, U2 = U[:n, :n], U[n:, :n]
    S = np.linalg.solve(U1.T, U2.T).T
    S = 0.5 * (S + S.T)
    return S, S @ C.T @ Ri


def sorted_eigs(M: np.ndarray) -> np.ndarray:
    """Eigenvalues sorted by (real part, imaginary part)."""
    e = np.linalg.eigvals(M)
    return e[np.lexsort((e.imag, e.real))]


def filter_are_residual(A, C, Q, R, S) -> float:
    r"""Relative residual of :math:`AS + SA^\top + \mathbf Q - SC^\top\mathbf R^{-1}CS`
    (Frobenius norm divided by the sum of the norms of the four terms)."""
    Ri = np.linalg.inv(R)
    t = [A @ S, S @ A.T, Q, -S @ C.T @ Ri @ C @ S]
    return V.rel(np.linalg.norm(sum(t)), sum(np.linalg.norm(x) for x in t))


def info_are_residual(A, C, Q, R, P) -> float:
    r"""Relative residual of :math:`PA + A^\top P + P\mathbf QP - C^\top\mathbf R^{-1}C`."""
    t = [P @ A, A.T @ P, P @ Q @ P, -C.T @ np.linalg.inv(R) @ C]
    return V.rel(np.linalg.norm(sum(t)), sum(np.linalg.norm(x) for x in t))


def lyapunov_identity_residual(A, C, Q, R, P, K) -> float:
    r"""Relative residual of :math:`(A-KC)^\top P + P(A-KC) + P\mathbf QP + C^\top\mathbf R^{-1}C`.

    Zero iff ``K = P^{-1} C^T R^{-1}`` and ``P`` solves the information ARE; it says that
    :math:`V(e) = e^\top P e` is a Lyapunov function of the optimal error dynamics.
    """
    Acl = A - K @ C
    t = [Acl.T @ P, P @ Acl, P @ Q @ P, C.T @ np.linalg.inv(R) @ C]
    return V.rel(np.linalg.norm(sum(t)), sum(np.linalg.norm(x) for x in t))
