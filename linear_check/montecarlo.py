r"""Monte-Carlo confirmation of the steady-state error covariances.

The plant :math:`\dot x = Ax + w` and every observer :math:`\dot z_i = F_iz_i + G_iy` are
stacked into one linear system of state :math:`X = (x, z_1, \dots)` and simulated exactly
over each step of length ``dt``:

* process noise ``w``: continuous white noise of intensity ``Q``; its exact discretisation
  over one step is Gaussian with the Van Loan covariance
  :math:`Q_d = \int_0^{dt} e^{Ms}B_wQB_w^\top e^{M^\top s}ds` (:math:`= Q\,dt + O(dt^2)` on
  ``x``, and correlated with the ``z_i`` it drives through ``y = Cx``);
* measurement noise: one sample :math:`v_k \sim \mathcal N(0, R/dt)` per step, held over the
  step (zero-order hold), i.e. white noise of intensity ``R`` in the limit ``dt -> 0``.

Because ``y`` is fed to the observers as ``C x(t) + v_k`` (not a held ``C x_k``), the latent
error :math:`e_i = z_i - T_ix` obeys :math:`\dot e_i = F_ie_i + G_iv - T_iw` exactly, so the
empirical covariance of :math:`\tau_ie_i` converges to the continuous-time
:math:`\tau_i\Sigma_{e,i}\tau_i^\top` up to :math:`O(dt)`, even for an unstable plant.
"""

from __future__ import annotations

import logging
from typing import Mapping, Sequence

import numpy as np
import scipy.linalg as sla
from tqdm.auto import tqdm

from . import _validate as V
from .errors import ShapeError

log = logging.getLogger(__name__)


def _psd_factor(M: np.ndarray) -> np.ndarray:
    w, U = np.linalg.eigh(0.5 * (M + M.T))
    return U * np.sqrt(np.clip(w, 0.0, None))


def simulate_error_covariances(A, C, Q, R, observers: Mapping[str, Sequence], *,
                               n_traj: int = 400, t_final: float = 30.0, dt: float = 0.01,
                               burn_in: float = 10.0, seed: int = 0,
                               progress: bool = False) -> dict:
    r"""Empirical steady-state covariance of :math:`\hat x_i - x` for linear KKL observers.

    Parameters
    ----------
    A, C, Q, R : arrays
        Plant and noise intensities.
    observers : mapping name -> (F, G, tau)
        ``z' = F z + G y``, ``xhat = tau z``; ``F`` (nz, nz), ``G`` (nz, ny), ``tau`` (nx, nz).
    n_traj : int
        Parallel trajectories (vectorised).
    t_final, dt, burn_in : float
        Horizon, step and discarded transient (s). All trajectories start at x = 0, z = 0.
    seed : int
        Seed of ``numpy.random.default_rng``: same seed, same numbers.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    dict
        name -> ``{"cov": (nx, nx) empirical E[(xhat-x)(xhat-x)^T] over trajectories and the
        steps after ``burn_in``, "n_samples": int}``.
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    nx, ny = A.shape[0], C.shape[0]
    if not (dt > 0 and t_final > burn_in >= 0 and n_traj >= 1):
        raise ShapeError(f"need dt > 0, t_final > burn_in >= 0, n_traj >= 1; got dt={dt}, "
                         f"t_final={t_final}, burn_in={burn_in}, n_traj={n_traj}")
    names = list(observers)
    blocks, slices, taus, off = [], {}, {}, nx
    for name in names:
        F, G, tau = observers[name]
        F = V.square(F, f"F[{name}]")
        nz = F.shape[0]
        G = V.as_matrix(G, f"G[{name}]", shape=(nz, ny))
        taus[name] = V.as_matrix(tau, f"tau[{name}]", shape=(nx, nz))
        blocks.append((F, G))
        slices[name] = slice(off, off + nz)
        off += nz
    n = off
    M = np.zeros((n, n))
    Bv = np.zeros((n, ny))
    M[:nx, :nx] = A
    for name, (F, G) in zip(names, blocks):
        s = slices[name]
        M[s, s] = F
        M[s, :nx] = G @ C
        Bv[s] = G
    Phi = sla.expm(M * dt)
    # ZOH input matrix of the held measurement noise.
    aug = np.zeros((n + ny, n + ny))
    aug[:n, :n], aug[:n, n:] = M, Bv
    Gam = sla.expm(aug * dt)[:n, n:]
    # Van Loan: exact covariance of the integrated process noise.
    Bw = np.zeros((n, nx))
    Bw[:nx] = np.eye(nx)
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n], vl[:n, n:], vl[n:, n:] = -M, Bw @ Q @ Bw.T, M.T
    E = sla.expm(vl * dt)
    Qd = E[n:, n:].T @ E[:n, n:]
    Lw = _psd_factor(Qd)
    Lv = np.linalg.cholesky(R / dt)

    rng = np.random.default_rng(seed)
    steps = int(round(t_final / dt))
    k0 = int(round(burn_in / dt))
    X = np.zeros((n_traj, n))
    acc = {name: np.zeros((nx, nx)) for name in names}
    count = 0
    PhiT, GamT, LwT, LvT = Phi.T, Gam.T, Lw.T, Lv.T
    for k in tqdm(range(1, steps + 1), disable=not progress, desc="monte-carlo", leave=False):
        v = rng.standard_normal((n_traj, ny)) @ LvT
        w = rng.standard_normal((n_traj, n)) @ LwT
        X = X @ PhiT + v @ GamT + w
        if k > k0:
            x = X[:, :nx]
            for name in names:
                err = X[:, slices[name]] @ taus[name].T - x
                acc[name] += err.T @ err
            count += n_traj
    log.info("monte-carlo: %d trajectories x %d steps, %d samples kept", n_traj, steps, count)
    return {name: {"cov": 0.5 * (acc[name] + acc[name].T) / count, "n_samples": count}
            for name in names}
