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


def shared_eigenvalues(F: np.ndarray, A: np.ndarray, rtol: float = SEPARATION_RTOL
                       ) -> np.ndarray:
    """Eigenvalues of ``A`` within ``rtol * max(1, ||F||_2, ||A||_2)`` of an eigenvalue of ``F``.

    Empty exactly when :func:`spectral_separation` ``(F, A) > rtol``, i.e. when the Sylvester
    equation ``TA = FT + GC`` has a unique solution in the sense of :func:`solve_kkl_sylvester`.
    """
    lf, la = np.linalg.eigvals(F), np.linalg.eigvals(A)
    scale = max(1.0, np.linalg.norm(F, 2), np.linalg.norm(A, 2))
    d = np.min(np.abs(la[:, None] - lf[None, :]), axis=1)
    return la[d <= rtol * scale]


def format_eigenvalues(vals) -> str:
    """``'-1, -2+3j, -2-3j'``: eigenvalues with 4 significant digits, real ones without ``j``."""
    out = []
    for v in np.atleast_1d(np.asarray(vals, dtype=complex)):
        out.append(f"{v.real:.4g}" if abs(v.imag) <= 1e-12 * max(1.0, abs(v))
                   else f"{v.real:.4g}{v.imag:+.4g}j")
    return ", ".join(out)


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
        ``sigma(F)`` and ``sigma(A)`` intersect (relative separation <= 1e-10); the message
        names the shared eigenvalues.
    """
    F, G, A, C = _observer_shapes(F, G, A, C)
    shared = shared_eigenvalues(F, A)
    if shared.size:
        raise SylvesterNotUniqueError(
            f"sigma(F) and sigma(A) intersect at {format_eigenvalues(shared)}: the Sylvester "
            "equation TA = FT + GC has no unique solution; pass an F whose eigenvalues avoid "
            f"sigma(A) = {{{format_eigenvalues(np.linalg.eigvals(A))}}} "
            "(heuristic_observer(..., avoid=A) picks such poles)")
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


def check_conditioning(T: np.ndarray, name: str = "T", cond_max: float = COND_MAX, *,
                       advice: str | None = None) -> float:
    """Return ``cond_2(T)`` (ratio of extreme singular values); raise beyond ``cond_max``.

    Parameters
    ----------
    T : ndarray
    name : str
        Used in the message.
    cond_max : float
    advice : str, optional
        What the caller should change, ending the message; default "choose a
        better-conditioned ``name`` (or other latent poles)".

    Raises
    ------
    IllConditionedError
    """
    s = np.linalg.svd(T, compute_uv=False)
    c = float(s[0] / s[-1]) if s[-1] > 0 else np.inf
    if not c <= cond_max:
        if advice is None:
            advice = f"choose a better-conditioned {name} (or other latent poles)"
        raise IllConditionedError(
            f"{name} is ill-conditioned (cond = {c:.3e} > {cond_max:.0e}); its inverse "
            f"amplifies roundoff beyond use: {advice}")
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


#: relative distance (see :func:`heuristic_observer`) that default latent poles keep from the
#: eigenvalues they must avoid.
AVOID_RTOL = 1e-3
#: factor applied to ``omega`` at each retry of :func:`heuristic_observer` with ``avoid``.
AVOID_STEP = 1.25


def _relative_distance(p: np.ndarray, a: np.ndarray) -> float:
    """``min_ij |p_i - a_j| / max(|p_i|, |a_j|)`` for nonzero ``p_i`` (``inf`` if ``a`` is
    empty)."""
    if a.size == 0:
        return np.inf
    d = np.abs(p[:, None] - a[None, :])
    return float(np.min(d / np.maximum(np.abs(p)[:, None], np.abs(a)[None, :])))


def heuristic_observer(nz: int, ny: int, *, poles=None, kind: str = "bessel",
                       omega: float = 1.0, G=None, seed: int = 0, avoid=None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A heuristic latent pair ``(F, G)``: F Hurwitz from ``poles`` (or :func:`heuristic_poles`),
    G given or seeded Gaussian, with ``(F, G)`` controllable.

    Parameters
    ----------
    nz, ny : int
        Latent and output dimensions.
    poles : array_like, optional
        Eigenvalues of F (conjugate pairs for complex ones). Default
        ``heuristic_poles(nz, kind, omega)``.
    kind : {'bessel', 'diagonal'}
    omega : float
        Scale of the default poles.
    G : (nz, ny) array_like, optional
        Output injection; default seeded Gaussian.
    seed : int
    avoid : array_like, optional
        A square matrix (typically the plant's A) or a 1-D list of eigenvalues that the poles
        of F must avoid, so that the Sylvester equation ``TA = FT + GC`` is uniquely solvable.
        Default poles closer than ``AVOID_RTOL = 1e-3`` to one of them (``|p - a| <=
        AVOID_RTOL * max(|p|, |a|)``) are rescaled: ``omega`` is multiplied by
        ``AVOID_STEP = 1.25`` until none is (deterministic).

    Returns
    -------
    F : (nz, nz) ndarray
    G : (nz, ny) ndarray

    Raises
    ------
    NotControllableError
        The given G leaves a mode of F uncontrollable.
    SylvesterNotUniqueError
        Explicit ``poles`` come within ``AVOID_RTOL`` of an eigenvalue in ``avoid``.
    """
    a = np.zeros(0, dtype=complex)
    if avoid is not None:
        arr = np.asarray(avoid, dtype=complex)
        a = np.linalg.eigvals(arr) if arr.ndim == 2 else np.atleast_1d(arr).reshape(-1)
    if poles is None:
        p = heuristic_poles(nz, kind, omega)
        # a pole p and an eigenvalue a are close for at most one scale of the geometric
        # sequence (the window |s p - a| <= 1e-3 max(|s p|, |a|) is far narrower than a step
        # of 1.25), so nz * len(a) rescalings always reach a free scale
        for _ in range(nz * a.size):
            if _relative_distance(p, a) > AVOID_RTOL:
                break
            omega *= AVOID_STEP
            p = heuristic_poles(nz, kind, omega)
        F = poles_to_real_matrix(p)
    else:
        F = poles_to_real_matrix(poles)
        p = np.asarray(poles, dtype=complex).reshape(-1)
        if _relative_distance(p, a) <= AVOID_RTOL:
            raise SylvesterNotUniqueError(
                f"the poles {format_eigenvalues(p)} come within {AVOID_RTOL:.0e} (relative) of "
                f"the eigenvalues to avoid {format_eigenvalues(a)}; pass other poles= (or "
                "poles=None to let heuristic_observer choose)")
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
    check_conditioning(best, advice="no well-conditioned element of the intertwiner space was "
                       f"drawn in {tries} tries; pass another seed")
    return best
