r"""Linear KKL observers with a latent dimension above the state's (nz > nx).

For an injective :math:`T\in\mathbb R^{n_z\times n_x}` and a left inverse :math:`\tau`
(:math:`\tau T = I`, default the Moore-Penrose :math:`T^+`), let the columns of ``N`` span
:math:`\ker\tau`. In the basis :math:`W = [T\ N]` of :math:`\mathbb R^{n_z}` every observer
solving :math:`FT = TA - GC` with :math:`\Psi = \tau G = K_{opt}` reads

.. math:: G = TK_{opt} + Ng_\perp,\qquad
          F = W\begin{bmatrix} A - K_{opt}C & M_{12} \\ -g_\perp C & M_{22}\end{bmatrix}W^{-1}.

It is locally optimal in the paper's sense (:math:`\Psi = K_{opt}`) whatever
:math:`g_\perp, M_{12}, M_{22}`, but its error covariance equals the Kalman covariance S only
without noise leak: the *transversal injection* :math:`(I - T\tau)G = Ng_\perp` puts
measurement noise into :math:`\ker\tau`, and the *transversal leak*
:math:`\tau F(I - T\tau)` (:math:`= M_{12}` in these coordinates) couples it back into
:math:`\hat x`. If either vanishes, :math:`\Sigma_{\hat x} = S`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

from . import _validate as V
from .errors import NotHurwitzError, ShapeError
from .sylvester import check_conditioning, spectral_separation


class LatentObserver(NamedTuple):
    """A linear KKL observer ``z' = F z + G y, xhat = tau z`` with its immersion ``T`` and
    ``N`` (orthonormal basis of ker tau, nz x (nz - nx))."""

    F: np.ndarray
    G: np.ndarray
    T: np.ndarray
    tau: np.ndarray
    N: np.ndarray


def left_inverse(T) -> np.ndarray:
    """Moore-Penrose left inverse ``T^+ = (T^T T)^{-1} T^T`` of an injective ``T``.

    Raises
    ------
    ShapeError
        ``T`` has fewer rows than columns.
    IllConditionedError
        ``T`` is not (numerically) injective.
    """
    T = V.as_matrix(T, "T")
    if T.shape[0] < T.shape[1]:
        raise ShapeError(f"T must be nz x nx with nz >= nx, got {T.shape}")
    check_conditioning(T)
    return np.linalg.pinv(T)


def transversal_basis(tau) -> np.ndarray:
    """Orthonormal basis ``N`` (nz x (nz - nx)) of ``ker tau``."""
    tau = V.as_matrix(tau, "tau")
    nx, nz = tau.shape
    N = sla.null_space(tau)
    if N.shape[1] != nz - nx:
        raise ShapeError(f"tau ({nx}x{nz}) must have full row rank; its kernel has dimension "
                         f"{N.shape[1]}, not {nz - nx}")
    return N


def transversal_injection(G, T, tau) -> float:
    r"""``||(I - T tau) G||_2``: how much of G injects y transversally to range T.

    Equals :math:`\|N^\top G\|_2` for orthonormal ``N`` spanning :math:`\ker\tau` when
    :math:`\tau = T^+` (then :math:`\ker\tau = (\operatorname{range}T)^\perp`).
    """
    T, tau, G = np.asarray(T, float), np.asarray(tau, float), np.asarray(G, float)
    return float(np.linalg.norm((np.eye(T.shape[0]) - T @ tau) @ G, 2))


def transversal_leak(F, T, tau) -> float:
    r"""``||tau F (I - T tau)||_2``: coupling of the transversal directions back into xhat
    (zero iff :math:`\ker\tau` is F-invariant)."""
    T, tau, F = np.asarray(T, float), np.asarray(tau, float), np.asarray(F, float)
    return float(np.linalg.norm(tau @ F @ (np.eye(T.shape[0]) - T @ tau), 2))


def default_transversal_pole(A, Acl) -> float:
    """Default pole of the transversal block ``M22 = pole I``: twice the fastest closed-loop
    real part, moved if it would collide with an eigenvalue of A."""
    pole = 2.0 * float(np.min(np.linalg.eigvals(Acl).real))
    pole = min(pole, -1e-3)
    for _ in range(20):
        if spectral_separation(np.array([[pole]]), A) > 1e-6:
            break
        pole *= 1.5
    return pole


def lifted_observer(A, C, K_opt, T, tau=None, *, M22=None, g_perp=None, M12=None,
                    require_hurwitz: bool = True) -> LatentObserver:
    r"""Build the nz >= nx observer with :math:`\tau G = K_{opt}` and :math:`FT = TA - GC`.

    .. math:: G = TK_{opt} + Ng_\perp,\quad F = W\begin{bmatrix} A - K_{opt}C & M_{12} \\
              -g_\perp C & M_{22}\end{bmatrix}W^{-1},\quad W = [T\ N].

    Parameters
    ----------
    A, C, K_opt : arrays
        Plant and optimal gain (``K_opt`` from :func:`linear_check.solve_filter_are`).
    T : (nz, nx) array_like
        Injective immersion.
    tau : (nx, nz) array_like, optional
        Left inverse, default ``pinv(T)``.
    M22 : (nz-nx, nz-nx), optional
        Transversal dynamics; default ``p I`` with :func:`default_transversal_pole`.
    g_perp : (nz-nx, ny), optional
        Transversal injection (default 0: no injection, covariance exactly S).
    M12 : (nx, nz-nx), optional
        Transversal-to-x coupling (default 0: ker tau F-invariant, covariance exactly S).
    require_hurwitz : bool
        Raise :class:`NotHurwitzError` if the resulting F is not Hurwitz.

    Returns
    -------
    LatentObserver
    """
    A = V.square(A, "A")
    nx = A.shape[0]
    C = V.as_matrix(C, "C", shape=(None, nx))
    ny = C.shape[0]
    K = V.as_matrix(K_opt, "K_opt", shape=(nx, ny))
    T = V.as_matrix(T, "T", shape=(None, nx))
    nz = T.shape[0]
    if nz < nx:
        raise ShapeError(f"T must be nz x nx with nz >= nx = {nx}, got {T.shape}")
    if tau is None:
        tau = left_inverse(T)
    else:
        tau = V.as_matrix(tau, "tau", shape=(nx, nz))
        check_conditioning(T)
        err = np.linalg.norm(tau @ T - np.eye(nx))
        if err > 1e-10 * max(1.0, np.linalg.norm(tau) * np.linalg.norm(T)):
            raise ShapeError(f"tau must be a left inverse of T (||tau T - I|| = {err:.2e})")
    nt = nz - nx
    N = transversal_basis(tau) if nt else np.zeros((nz, 0))
    Acl = A - K @ C
    if M22 is None:
        M22 = default_transversal_pole(A, Acl) * np.eye(nt)
    M22 = V.as_matrix(M22, "M22", shape=(nt, nt)) if nt else np.zeros((0, 0))
    g_perp = np.zeros((nt, ny)) if g_perp is None or not nt else V.as_matrix(
        g_perp, "g_perp", shape=(nt, ny))
    M12 = np.zeros((nx, nt)) if M12 is None or not nt else V.as_matrix(
        M12, "M12", shape=(nx, nt))
    W = np.hstack([T, N])
    check_conditioning(W, "[T N]")
    B = np.block([[Acl, M12], [-g_perp @ C, M22]])
    F = W @ np.linalg.solve(W.T, B.T).T  # W B W^-1
    G = T @ K + N @ g_perp
    if require_hurwitz:
        a = float(np.max(np.linalg.eigvals(F).real))
        if not a < 0:
            raise NotHurwitzError(f"the lifted observer's F is not Hurwitz (spectral abscissa "
                                  f"{a:.4g}); make M22 more stable or g_perp / M12 smaller")
    return LatentObserver(F, G, T, tau, N)


def random_transversal(nz: int, nx: int, ny: int, *, seed: int = 0, scale: float = 1.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Seeded Gaussian ``(g_perp, M12)`` of shapes ``(nz-nx, ny)``, ``(nx, nz-nx)`` times
    ``scale``: the free transversal parts of :func:`lifted_observer`."""
    rng = np.random.default_rng(seed)
    return (scale * rng.standard_normal((nz - nx, ny)),
            scale * rng.standard_normal((nx, nz - nx)))
