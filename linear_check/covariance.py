r"""Steady-state error covariances of linear observers under white noise.

Plant :math:`\dot x = Ax + w,\ y = Cx + v`, with white noises of intensities
:math:`\mathbf Q` and :math:`\mathbf R`.

* Observer in x-coordinates :math:`\dot{\hat x} = A\hat x + \Psi(y - C\hat x)`: the error
  :math:`\hat x - x` has the covariance :math:`\Sigma_\Psi` solving

  .. math:: (A-\Psi C)\Sigma + \Sigma(A-\Psi C)^\top + \mathbf Q + \Psi\mathbf R\Psi^\top = 0.

  :math:`\Sigma_\Psi \succeq S` with equality iff :math:`\Psi = K_{opt}` (Kalman optimality).

* Linear KKL observer :math:`\dot z = Fz + Gy,\ \hat x = \tau z` with :math:`FT = TA - GC`,
  :math:`\tau T = I`: the latent error :math:`e = z - Tx` obeys
  :math:`\dot e = Fe + Gv - Tw`, hence

  .. math:: F\Sigma_e + \Sigma_e F^\top + G\mathbf RG^\top + T\mathbf QT^\top = 0,\qquad
            \Sigma_{\hat x} = \tau\Sigma_e\tau^\top.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from . import _validate as V
from .errors import InconsistentObserverError, NotHurwitzError, ShapeError
from .sylvester import sylvester_residual

#: relative residual above which (F, G, T, tau) is refused as "not a KKL observer".
CONSISTENCY_RTOL = 1e-8


def _hurwitz(M: np.ndarray, name: str) -> None:
    a = float(np.max(np.linalg.eigvals(M).real))
    if not a < 0:
        raise NotHurwitzError(f"{name} must be Hurwitz (all eigenvalues with Re < 0); its "
                              f"spectral abscissa is {a:.6g}, so the error covariance is "
                              "unbounded")


def observer_error_covariance(A, C, Q, R, Psi) -> np.ndarray:
    r"""Steady-state covariance :math:`\Sigma_\Psi` of :math:`\hat x - x` for the gain Psi.

    Solves :math:`(A-\Psi C)\Sigma + \Sigma(A-\Psi C)^\top + \mathbf Q + \Psi\mathbf R
    \Psi^\top = 0` with ``scipy.linalg.solve_continuous_lyapunov``.

    Raises
    ------
    NotHurwitzError
        ``A - Psi C`` is not Hurwitz.
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    Psi = V.as_matrix(Psi, "Psi", shape=(A.shape[0], C.shape[0]))
    Acl = A - Psi @ C
    _hurwitz(Acl, "A - Psi C")
    Sig = sla.solve_continuous_lyapunov(Acl, -(Q + Psi @ R @ Psi.T))
    return 0.5 * (Sig + Sig.T)


def kkl_error_covariance(F, G, T, tau, A, C, Q, R, *, return_latent: bool = False):
    r"""Steady-state covariance :math:`\Sigma_{\hat x} = \tau\Sigma_e\tau^\top` of a linear
    KKL observer ``z' = F z + G y, xhat = tau z``.

    Parameters
    ----------
    F : (nz, nz), G : (nz, ny), T : (nz, nx), tau : (nx, nz)
        The observer; must satisfy ``F T = T A - G C`` and ``tau T = I`` (relative 1e-8).
    A, C, Q, R
        The plant and its noise intensities.
    return_latent : bool
        Also return :math:`\Sigma_e` (nz x nz).

    Returns
    -------
    Sigma_xhat : (nx, nx) ndarray, or ``(Sigma_xhat, Sigma_e)``

    Raises
    ------
    InconsistentObserverError
        The Sylvester equation or ``tau T = I`` does not hold, so ``xhat - x = tau e`` fails.
    NotHurwitzError
        F is not Hurwitz.
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    nx, ny = A.shape[0], C.shape[0]
    F = V.square(F, "F")
    nz = F.shape[0]
    G = V.as_matrix(G, "G", shape=(nz, ny))
    T = V.as_matrix(T, "T", shape=(nz, nx))
    tau = V.as_matrix(tau, "tau", shape=(nx, nz))
    if nz < nx:
        raise ShapeError(f"the latent dimension nz = {nz} must be >= nx = {nx}")
    res = sylvester_residual(T, F, G, A, C)
    if res > CONSISTENCY_RTOL:
        raise InconsistentObserverError(f"F T != T A - G C (relative residual {res:.2e}); "
                                        "solve the Sylvester equation for T first")
    left = np.linalg.norm(tau @ T - np.eye(nx))
    if left > CONSISTENCY_RTOL * max(1.0, np.linalg.norm(tau) * np.linalg.norm(T)):
        raise InconsistentObserverError(f"tau T != I (||tau T - I|| = {left:.2e}); use "
                                        "tau = pinv(T) or another left inverse")
    _hurwitz(F, "F")
    Se = sla.solve_continuous_lyapunov(F, -(G @ R @ G.T + T @ Q @ T.T))
    Se = 0.5 * (Se + Se.T)
    Sx = tau @ Se @ tau.T
    Sx = 0.5 * (Sx + Sx.T)
    return (Sx, Se) if return_latent else Sx
