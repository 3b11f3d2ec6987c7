"""The filter baselines as one CasADi step each (a reference for the deployed observer: cost,
MPC; the compiled rollouts of the evaluation).

* :func:`ekf_step_function`: the sampled-data EKF ``ekf`` of
  :class:`~kkl_casadi.evaluation.EKF` — the measurement update with ``y_k`` at t_k, then the
  prediction to t_{k+1};
* :func:`ekf_ct_step_function`: the continuous-time EKF ``ekf_ct`` of
  :class:`~kkl_casadi.evaluation.baselines.EKFContinuous` — one joint RK4 step of
  ``(x̂, S)`` over [t_k, t_{k+1}] with y linear between y_k and y_{k+1}.

* :func:`ukf_step_function`: the unscented filter ``ukf`` of
  :class:`~kkl_casadi.evaluation.baselines.UKF` — the same update and prediction through
  sigma points.

Each follows its torch filter operation by operation (docs/design.md, "Sample alignment").
A known input enters in one of two ways: the system's own input (a
:class:`~kkl_casadi.systems.SymbolicSystem` with ``nu > 0``: ``f(x, u)``, ``h(x, u)``, as the
torch filters use it), or ``input_matrix`` ``B`` of an autonomous system (``f(x) + B u``,
``h(x)``).  Either way ``u = u_k`` is held over [t_k, t_{k+1}].
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..evaluation.baselines import unscented_weights
from ..systems import SymbolicSystem
from ..weights import weight_matrix
from .errors import DeployError

__all__ = ["ekf_ct_step_function", "ekf_step_function", "ukf_step_function"]


def _model(system, input_matrix):
    """``(u or None, f, h, A, C)``: the symbols of the known input and the model's functions
    of ``(x, u)`` (``u`` ignored where it does not enter)."""
    if not isinstance(system, SymbolicSystem):
        raise DeployError(f"system must be a SymbolicSystem, got {type(system).__name__}")
    nx = system.nx
    if system.nu:
        if input_matrix is not None:
            raise DeployError(f"{system.name} has its own known input (nu = {system.nu}); "
                              "input_matrix is for an autonomous system: drop it")
        u = ca.SX.sym("u", system.nu)
        return (u, lambda x, uu: system.f(x, uu), lambda x, uu: system.h(x, uu),
                lambda x, uu: system.A(x, uu), lambda x, uu: system.C(x, uu))
    if input_matrix is None:
        return (None, lambda x, _u: system.f(x), lambda x, _u: system.h(x),
                lambda x, _u: system.A(x), lambda x, _u: system.C(x))
    B = np.atleast_2d(np.asarray(input_matrix, dtype=float))
    if B.ndim != 2 or B.shape[0] != nx or not np.all(np.isfinite(B)):
        raise DeployError(f"input_matrix must be a finite ({nx}, nu) matrix, got shape "
                          f"{B.shape}")
    u = ca.SX.sym("u", B.shape[1])
    Bm = ca.DM(B)
    return (u, lambda x, uu: system.f(x) + ca.mtimes(Bm, uu), lambda x, _u: system.h(x),
            lambda x, _u: system.A(x), lambda x, _u: system.C(x))


def _sym(M):
    return 0.5 * (M + M.T)


def _sampled_function(name, x, S, y, u, dt, xf, Sf, x_next, S_next) -> ca.Function:
    """The step of a sampled-data filter: ``(x, S, y, [u], dt) -> (xhat, S_filtered, x_next,
    S_next)``."""
    ins, names = [x, S, y], ["x", "S", "y"]
    if u is not None:
        ins.append(u)
        names.append("u")
    return ca.Function(name, ins + [dt], [xf, Sf, x_next, S_next], names + ["dt"],
                       ["xhat", "S_filtered", "x_next", "S_next"])


def ekf_step_function(system: SymbolicSystem, Q=1.0, R=1.0, *, input_matrix=None,
                      name: str = "ekf_step") -> ca.Function:
    """One step of the sampled-data EKF of :class:`~kkl_casadi.evaluation.EKF` in CasADi.

    At t_k, from the prediction ``(x, S)``: the update with ``y = y_k``,

    .. math::

        K = S C^\\top (C S C^\\top + R_d)^{-1}, \\quad
        \\hat x_{k|k} = x + K (y_k - h(x)), \\quad
        S_{k|k} = (I - K C) S (I - K C)^\\top + K R_d K^\\top,

    with ``C = ∂h/∂x`` at ``x`` and ``R_d = R / dt``; then the prediction to
    t_{k+1} = t_k + dt: one RK4 step of ``ẋ = f(x)`` jointly with the variational equation
    ``Φ' = A(x) Φ``, ``Φ(0) = I`` (``Φ`` is the Jacobian of the RK4 map), and
    ``S_{k+1} = Φ S_{k|k} Φᵀ + Q dt``; both covariances symmetrized, ``(S + Sᵀ)/2`` — the step of
    :meth:`EKF.simulate_with_cov <kkl_casadi.evaluation.EKF.simulate_with_cov>`.  Start with
    ``(x, S) = (x̂_0, S_0)`` at t_0 and feed each output ``(x_next, S_next)`` back with the next
    sample; ``xhat`` is the estimate at t_k from y_0 … y_k.

    Parameters
    ----------
    system : SymbolicSystem
        With known inputs (``nu > 0``) the function takes ``u``: ``h(x, u_k)`` in the update
        and ``f(x, u_k)`` over [t_k, t_{k+1}], as the torch filter.
    Q, R : weights (scalar, diagonal or matrix; Q ⪰ 0, R ≻ 0), the continuous-time densities
    input_matrix : array_like (nx, nu), optional
        ``B`` of an input entering an autonomous system affinely, ``f(x) + B u`` (``h`` does
        not see it); then the function takes ``u`` too.  Refused for a system with its own
        input.
    name : str

    Returns
    -------
    casadi.Function
        ``(x (nx), S (nx, nx), y (ny), dt) -> (xhat, S_filtered, x_next, S_next)``, or
        ``(x, S, y, u (nu), dt) -> ...`` with an input (``u = u_k``, held over the step that
        follows).  ``xhat``, ``S_filtered`` = ``x̂_{k|k}``, ``S_{k|k}``; ``x_next``,
        ``S_next`` = the prediction at t_{k+1}.  Where ``h`` does not see ``u``
        (``input_matrix``) the first two outputs do not depend on ``u``.
    """
    u, f, h, A, C = _model(system, input_matrix)
    nx, ny = system.nx, system.ny
    Qm = ca.DM(weight_matrix(Q, nx, "Q", definite=False))
    Rm = ca.DM(weight_matrix(R, ny, "R", definite=True))
    x = ca.SX.sym("x", nx)
    S = ca.SX.sym("S", nx, nx)
    y = ca.SX.sym("y", ny)
    dt = ca.SX.sym("dt")
    eye = ca.DM.eye(nx)
    # the update with y_k
    Rd = Rm / dt
    Ck = C(x, u)
    CS = ca.mtimes(Ck, S)
    Syy = ca.mtimes(CS, Ck.T) + Rd
    gain = ca.solve(Syy, CS).T                      # S Cᵀ (C S Cᵀ + R_d)⁻¹
    xf = x + ca.mtimes(gain, y - h(x, u))
    IKC = eye - ca.mtimes(gain, Ck)
    Sf = _sym(ca.mtimes([IKC, S, IKC.T]) + ca.mtimes([gain, Rd, gain.T]))
    # the prediction to t_{k+1}: RK4 of (x' = f(x), Φ' = A(x) Φ) from (x̂_{k|k}, I)

    def rhs(xx, PP):
        return f(xx, u), ca.mtimes(A(xx, u), PP)

    h2, h6 = 0.5 * dt, dt / 6.0
    k1x, k1p = rhs(xf, eye)
    k2x, k2p = rhs(xf + h2 * k1x, eye + h2 * k1p)
    k3x, k3p = rhs(xf + h2 * k2x, eye + h2 * k2p)
    k4x, k4p = rhs(xf + dt * k3x, eye + dt * k3p)
    x_next = xf + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
    Phi = eye + h6 * (k1p + 2.0 * k2p + 2.0 * k3p + k4p)
    S_next = _sym(ca.mtimes([Phi, Sf, Phi.T]) + Qm * dt)
    return _sampled_function(name, x, S, y, u, dt, xf, Sf, x_next, S_next)


def ekf_ct_step_function(system: SymbolicSystem, Q=1.0, R=1.0, *, input_matrix=None,
                         name: str = "ekf_ct_step") -> ca.Function:
    """One step of the continuous-time EKF of
    :class:`~kkl_casadi.evaluation.baselines.EKFContinuous` (``ekf_ct``) in CasADi.

    .. math::

        \\dot{\\hat x} = f(\\hat x) + S C^\\top R^{-1} (y - h(\\hat x)), \\qquad
        \\dot S = A S + S A^\\top + Q - S C^\\top R^{-1} C S,

    one joint RK4 step on ``(x̂, S)`` from t_k to t_{k+1} = t_k + dt, taken when
    ``y = y_{k+1}`` has arrived, with y linear from ``y_prev = y_k`` to ``y`` (RK4's stages
    at y_k, the midpoint twice, y_{k+1}) and the known input ``u = u_k`` held; then
    ``S ← (S + Sᵀ)/2`` — the step of :meth:`EKFContinuous.simulate_with_cov
    <kkl_casadi.evaluation.baselines.EKFContinuous.simulate_with_cov>`, Riccati update
    included.  The estimate at t_0 is ``(x̂_0, S_0)`` itself.

    Parameters
    ----------
    system, Q, R, input_matrix, name
        As for :func:`ekf_step_function` (a system with known inputs: ``f(x, u)``,
        ``h(x, u)``; ``input_matrix``: ``f(x) + B u`` of an autonomous system).

    Returns
    -------
    casadi.Function
        ``(x (nx), S (nx, nx), y_prev (ny), y (ny), dt) -> (x_next, S_next)``, or
        ``(x, S, y_prev, y, u (nu), dt) -> (x_next, S_next)`` with an input.
    """
    u, f, h, A, C = _model(system, input_matrix)
    nx, ny = system.nx, system.ny
    Qm = ca.DM(weight_matrix(Q, nx, "Q", definite=False))
    Rm = weight_matrix(R, ny, "R", definite=True)
    R_inv = np.linalg.inv(Rm)
    R_inv = ca.DM(0.5 * (R_inv + R_inv.T))
    x = ca.SX.sym("x", nx)
    S = ca.SX.sym("S", nx, nx)
    y_prev = ca.SX.sym("y_prev", ny)
    y = ca.SX.sym("y", ny)
    dt = ca.SX.sym("dt")

    def rhs(xx, SS, yy):
        Cx = C(xx, u)
        SCt = ca.mtimes(SS, Cx.T)
        gain = ca.mtimes(SCt, R_inv)
        dx = f(xx, u) + ca.mtimes(gain, yy - h(xx, u))
        AS = ca.mtimes(A(xx, u), SS)
        dS = AS + AS.T + Qm - ca.mtimes(gain, SCt.T)
        return dx, dS

    y_mid = 0.5 * (y_prev + y)          # y linear over the step: RK4's stage values
    h2, h6 = 0.5 * dt, dt / 6.0
    k1x, k1s = rhs(x, S, y_prev)
    k2x, k2s = rhs(x + h2 * k1x, S + h2 * k1s, y_mid)
    k3x, k3s = rhs(x + h2 * k2x, S + h2 * k2s, y_mid)
    k4x, k4s = rhs(x + dt * k3x, S + dt * k3s, y)
    x_next = x + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
    S_next = _sym(S + h6 * (k1s + 2.0 * k2s + 2.0 * k3s + k4s))
    ins, names = [x, S, y_prev, y], ["x", "S", "y_prev", "y"]
    if u is not None:
        ins.append(u)
        names.append("u")
    return ca.Function(name, ins + [dt], [x_next, S_next], names + ["dt"],
                       ["x_next", "S_next"])


def ukf_step_function(system: SymbolicSystem, Q=1.0, R=1.0, *, alpha: float = 1.0,
                      beta: float = 2.0, kappa: float = 0.0,
                      name: str = "ukf_step") -> ca.Function:
    """One step of the unscented filter of :class:`~kkl_casadi.evaluation.baselines.UKF`
    (``ukf``) in CasADi: at t_k, from the prediction ``(x, S)``, the update with ``y = y_k``,

    .. math::

        χ = x ± \\text{columns of } L, \\; L L^\\top = (n + λ) S, \\quad
        \\hat y = Σ W^m h(χ), \\quad P_{yy} = Σ W^c (h(χ) − \\hat y)(·)^\\top + R_d,

        P_{xy} = Σ W^c (χ − x)(h(χ) − \\hat y)^\\top, \\quad K = P_{xy} P_{yy}^{-1}, \\quad
        \\hat x_{k|k} = x + K (y_k − \\hat y), \\quad S_{k|k} = S − K P_{yy} K^\\top,

    then the prediction: the sigma points of ``(x̂_{k|k}, S_{k|k})`` through one RK4 step of
    ``f`` over dt, their weighted mean and covariance plus ``Q dt``; ``R_d = R / dt``, every
    covariance symmetrized, the weights and λ of the torch filter (Wan & van der Merwe's
    scaled transform with ``alpha``, ``beta``, ``kappa``).  ``L`` is the Cholesky factor
    (``casadi.chol``); where ``(n + λ) S`` is not positive definite to rounding it is NaN,
    while the torch filter falls back to an eigenvalue-clamped factor: a caller compares the
    two only where this step's estimates are finite.

    Parameters
    ----------
    system : SymbolicSystem
        With known inputs (``nu > 0``) the function takes ``u``: ``h(χ, u_k)`` and
        ``f(χ, u_k)``, as the torch filter.
    Q, R : weights (scalar, diagonal or matrix; Q ⪰ 0, R ≻ 0), the continuous-time densities
    alpha, beta, kappa : float
        The spread of the sigma points (:func:`~kkl_casadi.evaluation.baselines.
        unscented_weights`), defaults those of the torch filter.
    name : str

    Returns
    -------
    casadi.Function
        ``(x (nx), S (nx, nx), y (ny), dt) -> (xhat, S_filtered, x_next, S_next)``, or
        ``(x, S, y, u (nu), dt) -> ...`` for a system with known inputs (``u = u_k``, held).
    """
    u, f, h, _A, _C = _model(system, None)
    nx, ny = system.nx, system.ny
    Qm = ca.DM(weight_matrix(Q, nx, "Q", definite=False))
    Rm = ca.DM(weight_matrix(R, ny, "R", definite=True))
    c, wm, wc = unscented_weights(nx, alpha, beta, kappa)
    c, wm, wc = float(c), [float(w) for w in wm], [float(w) for w in wc]
    x = ca.SX.sym("x", nx)
    S = ca.SX.sym("S", nx, nx)
    y = ca.SX.sym("y", ny)
    dt = ca.SX.sym("dt")

    def sigma(m, P):
        L = ca.chol(c * _sym(P)).T                  # lower: L Lᵀ = (n + λ) S
        return [m] + [m + L[:, i] for i in range(nx)] + [m - L[:, i] for i in range(nx)]

    def mean(pts):
        return sum((w * p for w, p in zip(wm, pts)), ca.SX.zeros(pts[0].shape))

    def cross(a, b):
        return sum((w * ca.mtimes(p, q.T) for w, p, q in zip(wc, a, b)),
                   ca.SX.zeros(a[0].shape[0], b[0].shape[0]))

    chi = sigma(x, S)                               # the update with y_k
    hy = [h(p, u) for p in chi]
    yhat = mean(hy)
    dy = [v - yhat for v in hy]
    Pyy = cross(dy, dy) + Rm / dt
    Pxy = cross([p - x for p in chi], dy)
    gain = ca.solve(Pyy, Pxy.T).T
    xf = x + ca.mtimes(gain, y - yhat)
    Sf = _sym(S - ca.mtimes([gain, Pyy, gain.T]))
    h2, h6 = 0.5 * dt, dt / 6.0                     # the prediction: RK4 of every point

    def rk4(p):
        k1 = f(p, u)
        k2 = f(p + h2 * k1, u)
        k3 = f(p + h2 * k2, u)
        k4 = f(p + dt * k3, u)
        return p + h6 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    pts = [rk4(p) for p in sigma(xf, Sf)]
    x_next = mean(pts)
    d = [p - x_next for p in pts]
    S_next = _sym(cross(d, d) + Qm * dt)
    return _sampled_function(name, x, S, y, u, dt, xf, Sf, x_next, S_next)
