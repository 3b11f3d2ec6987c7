r"""The KKL Sylvester equation and linear KKL observers (paper, Appendix A).

A linear KKL observer :math:`\dot z = Fz + Gy,\ \hat x = \tau z` of :math:`\dot x = Ax,\
y = Cx` rests on the Sylvester equation

.. math:: TA = FT + GC \quad (\Leftrightarrow\ FT - TA + GC = 0),

unique iff :math:`\sigma(F)\cap\sigma(A) = \emptyset`. Its effective gain is
:math:`\Psi = \tau G` (:math:`\tau = T^{-1}` for square T), and it is locally optimal iff
:math:`\Psi = K_{opt}`, i.e. :math:`G = TK_{opt}` and :math:`F = T(A - K_{opt}C)T^{-1}`.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.linalg as sla
import scipy.signal

from . import _validate as V
from .errors import (IllConditionedError, NotControllableError, NotHurwitzError, ShapeError,
                     SylvesterNotUniqueError)

#: relative eigenvalue separation under which sigma(F) and sigma(A) count as intersecting.
SEPARATION_RTOL = 1e-10
#: largest condition number accepted for a matrix that is inverted (T, [T N]).
COND_MAX = 1e8


def spectral_separation(F: np.ndarray, A: np.ndarray) -> float:
    """``min |lambda_i(F) - mu_j(A)|`` divided by ``max(1, ||F||_2, ||A||_2)``."""
    lf, la = np.linalg.eigvals(F), np.linalg.eigvals(A)
    scale = max(1.0, np.linalg.norm(F, 2), np.linalg.norm(A, 2))
    return float(np.min(np.abs(lf[:, None] - la[None, :]))) / scale


def _observer_shapes(F, G, A, C):
    A = V.square(A, "A")
    nx = A.shape[0]
    C = V.as_matrix(C, "C", shape=(None, nx))
    ny = C.shape[0]
    F = V.square(F, "F")
    nz = F.shape[0]
    G = V.as_matrix(G, "G", shape=(nz, ny))
    return F, G, A, C


def solve_kkl_sylvester(F, G, A, C, *, method: str = "control") -> np.ndarray:
    r"""Solve :math:`TA = FT + GC` for :math:`T \in \mathbb R^{n_z\times n_x}`.

    Parameters
    ----------
    F : (nz, nz) array_like
    G : (nz, ny) array_like
    A : (nx, nx) array_like
    C : (ny, nx) array_like
    method : {'control', 'scipy'}
        ``control.lyap(F, -A, G C)`` (solves :math:`FT - TA + GC = 0`) or
        ``scipy.linalg.solve_sylvester(F, -A, -G C)``.

    Raises
    ------
    SylvesterNotUniqueError
        ``sigma(F)`` and ``sigma(A)`` intersect (relative separation <= 1e-10).
    """
    F, G, A, C = _observer_shapes(F, G, A, C)
    sep = spectral_separation(F, A)
    if sep <= SEPARATION_RTOL:
        raise SylvesterNotUniqueError(
            f"sigma(F) and sigma(A) intersect (relative separation {sep:.2e}): the Sylvester "
            "equation TA = FT + GC has no unique solution. Move the poles of F away from the "
            "eigenvalues of A")
    if method == "control":
        T = control.lyap(F, -A, G @ C)
    elif method == "scipy":
        T = sla.solve_sylvester(F, -A, -G @ C)
    else:
        raise ValueError(f"method must be 'control' or 'scipy', got {method!r}")
    return np.asarray(T, dtype=float)


def sylvester_residual(T, F, G, A, C) -> float:
    """Relative residual ``||TA - FT - GC|| / (||TA|| + ||FT|| + ||GC||)`` (Frobenius)."""
    t = [T @ A, -F @ T, -G @ C]
    return V.rel(np.linalg.norm(sum(t)), sum(np.linalg.norm(x) for x in t))


def random_well_conditioned(rows: int, cols: int | None = None, *, seed: int = 0,
                            cond: float = 4.0) -> np.ndarray:
    """Seeded random ``rows x cols`` matrix with singular values spread in ``[1, cond]``.

    ``U diag(s) V^T`` with Haar-like orthogonal ``U``, ``V`` (QR of Gaussian matrices), so
    ``cond_2 = cond`` exactly when ``min(rows, cols) > 1``.
    """
    cols = rows if cols is None else cols
    if rows < 1 or cols < 1:
        raise ShapeError(f"need positive sizes, got {rows}x{cols}")
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.standard_normal((rows, rows)))
    W, _ = np.linalg.qr(rng.standard_normal((cols, cols)))
    k = min(rows, cols)
    s = np.geomspace(1.0, cond, k) if k > 1 else np.ones(1)
    return U[:, :k] @ np.diag(s) @ W[:, :k].T


def check_conditioning(T: np.ndarray, name: str = "T", cond_max: float = COND_MAX) -> float:
    """Return ``cond_2(T)`` (ratio of extreme singular values); raise beyond ``cond_max``.

    Raises
    ------
    IllConditionedError
    """
    s = np.linalg.svd(T, compute_uv=False)
    c = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
    if not c <= cond_max:
        raise IllConditionedError(
            f"{name} is ill-conditioned (cond = {c:.3e} > {cond_max:.0e}); its inverse "
            f"amplifies roundoff beyond use. Choose a better-conditioned {name} (or other "
            "latent poles)")
    return c


def matched_square_observer(A, C, K_opt, T) -> tuple[np.ndarray, np.ndarray]:
    r"""Locally optimal KKL observer for an invertible ``T`` (nz = nx).

    .. math:: F = T(A - K_{opt}C)T^{-1},\qquad G = TK_{opt}

    Raises
    ------
    ShapeError, IllConditionedError
    """
    A = V.square(A, "A")
    nx = A.shape[0]
    C = V.as_matrix(C, "C", shape=(None, nx))
    K = V.as_matrix(K_opt, "K_opt", shape=(nx, C.shape[0]))
    T = V.square(T, "T", nx)
    check_conditioning(T)
    F = T @ (A - K @ C) @ np.linalg.inv(T)
    return F, T @ K


def poles_to_real_matrix(poles) -> np.ndarray:
    """Real block-diagonal (modal) matrix with the given Hurwitz spectrum.

    Real poles give 1x1 blocks; each conjugate pair ``a +- bj`` a block ``[[a, b], [-b, a]]``.

    Raises
    ------
    NotHurwitzError, ShapeError
    """
    p = np.atleast_1d(np.asarray(poles, dtype=complex))
    if p.ndim != 1 or p.size == 0:
        raise ShapeError(f"poles must be a non-empty 1-D list, got {poles!r}")
    if np.any(p.real >= 0) or not np.all(np.isfinite(p)):
        raise NotHurwitzError(f"latent poles must have negative real parts, got {p}")
    scale = max(1.0, float(np.max(np.abs(p))))
    real = p[np.abs(p.imag) <= 1e-12 * scale].real
    upper = p[p.imag > 1e-12 * scale]
    lower = p[p.imag < -1e-12 * scale]
    if upper.size != lower.size or not np.allclose(np.sort_complex(upper),
                                                   np.sort_complex(lower.conj()),
                                                   rtol=1e-10, atol=1e-12 * scale):
        raise ShapeError(f"complex poles must come in conjugate pairs, got {p}")
    blocks = [np.array([[r]]) for r in np.sort(real)]
    blocks += [np.array([[z.real, z.imag], [-z.imag, z.real]]) for z in np.sort_complex(upper)]
    return sla.block_diag(*blocks)


def heuristic_poles(nz: int, kind: str = "bessel", omega: float = 1.0) -> np.ndarray:
    """Heuristic latent poles: ``'bessel'`` (normalized Bessel filter poles, ``norm='mag'``,
    scaled by ``omega``) or ``'diagonal'`` (``-omega * (1, 2, ..., nz)``)."""
    if nz < 1:
        raise ShapeError(f"nz must be >= 1, got {nz}")
    if not omega > 0:
        raise NotHurwitzError(f"omega must be positive, got {omega}")
    if kind == "bessel":
        return omega * scipy.signal.besselap(nz, norm="mag")[1]
    if kind == "diagonal":
        return -omega * np.arange(1.0, nz + 1.0)
    raise ValueError(f"kind must be 'bessel' or 'diagonal', got {kind!r}")


def controllability_rank(F: np.ndarray, G: np.ndarray) -> int:
    """Rank of ``[G, FG, ..., F^{nz-1}G]`` via the PBH test at every eigenvalue of F."""
    n = F.shape[0]
    scale = max(1.0, np.linalg.norm(F, 2), np.linalg.norm(G, 2))
    worst = n
    for lam in np.linalg.eigvals(F):
        s = np.linalg.svd(np.hstack([F - lam * np.eye(n), G]), compute_uv=False)
        worst = min(worst, int(np.sum(s > 1e-9 * scale)))
    return worst


def heuristic_observer(nz: int, ny: int, *, poles=None, kind: str = "bessel",
                       omega: float = 1.0, G=None, seed: int = 0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A heuristic latent pair ``(F, G)``: F Hurwitz from ``poles`` (or :func:`heuristic_poles`),
    G given or seeded Gaussian, with ``(F, G)`` controllable.

    Raises
    ------
    NotControllableError
        The given G leaves a mode of F uncontrollable.
    """
    F = poles_to_real_matrix(heuristic_poles(nz, kind, omega) if poles is None else poles)
    if F.shape[0] != nz:
        raise ShapeError(f"{F.shape[0]} poles given for nz = {nz}")
    return F, controllable_injection(F, G, ny, seed=seed)


def controllable_injection(F, G, ny: int, *, seed: int = 0) -> np.ndarray:
    """Check (or, for ``G=None``, draw a seeded) output injection G with (F, G) controllable.

    Raises
    ------
    NotControllableError
        A mode of F receives no output injection.
    """
    nz = F.shape[0]
    if G is None:
        G = np.random.default_rng(seed).standard_normal((nz, ny))
    G = V.as_matrix(G, "G", shape=(nz, ny))
    if controllability_rank(F, G) < nz:
        raise NotControllableError("(F, G) is not controllable: some latent mode receives no "
                                   "output injection; choose a different G")
    return G


def intertwiner(F: np.ndarray, M: np.ndarray, *, seed: int = 0, tries: int = 8) -> np.ndarray:
    r"""A well-conditioned injective ``T`` with :math:`FT = TM` (``F`` nz x nz, ``M`` nx x nx).

    Exists iff :math:`\sigma(M) \subseteq \sigma(F)` (with matching Jordan structure). Solved
    as the null space of :math:`I\otimes F - M^\top\otimes I` acting on ``vec(T)``; a seeded
    random element of it is returned (the best conditioned of ``tries``).

    Raises
    ------
    IllConditionedError
        No injective intertwiner exists (the spectra do not match).
    """
    nz, nx = F.shape[0], M.shape[0]
    L = np.kron(np.eye(nx), F) - np.kron(M.T, np.eye(nz))
    basis = sla.null_space(L, rcond=1e-9)
    if basis.shape[1] < nx:
        raise IllConditionedError(
            f"F has no invariant subspace on which it acts like A - K_opt C (null space of "
            f"dimension {basis.shape[1]} < {nx}): sigma(A - K_opt C) is not in sigma(F)")
    rng = np.random.default_rng(seed)
    best, best_c = None, np.inf
    for _ in range(tries):
        T = (basis @ rng.standard_normal(basis.shape[1])).reshape(nx, nz).T
        s = np.linalg.svd(T, compute_uv=False)
        c = s[0] / s[-1] if s[-1] > 0 else np.inf
        if c < best_c:
            best, best_c = T / s[0], c
    check_conditioning(best)
    return best
