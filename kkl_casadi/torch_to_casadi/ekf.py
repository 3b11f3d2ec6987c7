"""The EKF baseline as one CasADi step (a reference for the deployed observer: cost, MPC).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..systems import SymbolicSystem
from ..weights import weight_matrix
from .errors import DeployError

__all__ = ["ekf_step_function"]


def ekf_step_function(system: SymbolicSystem, Q=1.0, R=1.0, *, input_matrix=None,
                      name: str = "ekf_step") -> ca.Function:
    """One step of the continuous-time EKF of :class:`~kkl_casadi.evaluation.EKF` in CasADi.

    .. math::

        \\dot{\\hat x} = f(\\hat x) + B u + S C^\\top R^{-1} (y - h(\\hat x)), \\qquad
        \\dot S = A S + S A^\\top + Q - S C^\\top R^{-1} C S,

    one joint RK4 step on ``(x̂, S)`` with ``y`` (and ``u``) held, then ``S ← (S + Sᵀ)/2`` —
    the step of :meth:`EKF.simulate_with_cov <kkl_casadi.evaluation.EKF.simulate_with_cov>`,
    Riccati update included.

    Parameters
    ----------
    system : SymbolicSystem
    Q, R : weights (scalar, diagonal or matrix; Q ⪰ 0, R ≻ 0)
    input_matrix : array_like (nx, nu), optional
        ``B`` of an input entering affinely; then the function takes ``u`` too.
    name : str

    Returns
    -------
    casadi.Function
        ``(x (nx), S (nx, nx), y (ny), dt) -> (x_next, S_next)``, or
        ``(x, S, y, u (nu), dt) -> (x_next, S_next)`` with ``input_matrix``.
    """
    if not isinstance(system, SymbolicSystem):
        raise DeployError(f"system must be a SymbolicSystem, got {type(system).__name__}")
    nx, ny = system.nx, system.ny
    Qm = ca.DM(weight_matrix(Q, nx, "Q", definite=False))
    Rm = weight_matrix(R, ny, "R", definite=True)
    R_inv = np.linalg.inv(Rm)
    R_inv = ca.DM(0.5 * (R_inv + R_inv.T))
    x = ca.SX.sym("x", nx)
    S = ca.SX.sym("S", nx, nx)
    y = ca.SX.sym("y", ny)
    dt = ca.SX.sym("dt")
    inputs, names = [x, S, y], ["x", "S", "y"]
    drive = ca.SX.zeros(nx)
    if input_matrix is not None:
        B = np.atleast_2d(np.asarray(input_matrix, dtype=float))
        if B.ndim != 2 or B.shape[0] != nx or not np.all(np.isfinite(B)):
            raise DeployError(f"input_matrix must be a finite ({nx}, nu) matrix, got shape "
                              f"{B.shape}")
        u = ca.SX.sym("u", B.shape[1])
        inputs.append(u)
        names.append("u")
        drive = ca.mtimes(ca.DM(B), u)

    def rhs(xx, SS):
        Cx = system.C(xx)
        SCt = ca.mtimes(SS, Cx.T)
        gain = ca.mtimes(SCt, R_inv)
        dx = system.f(xx) + drive + ca.mtimes(gain, y - system.h(xx))
        AS = ca.mtimes(system.A(xx), SS)
        dS = AS + AS.T + Qm - ca.mtimes(gain, SCt.T)
        return dx, dS

    h2, h6 = 0.5 * dt, dt / 6.0
    k1x, k1s = rhs(x, S)
    k2x, k2s = rhs(x + h2 * k1x, S + h2 * k1s)
    k3x, k3s = rhs(x + h2 * k2x, S + h2 * k2s)
    k4x, k4s = rhs(x + dt * k3x, S + dt * k3s)
    x_next = x + h6 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
    S_next = S + h6 * (k1s + 2.0 * k2s + 2.0 * k3s + k4s)
    S_next = 0.5 * (S_next + S_next.T)
    return ca.Function(name, inputs + [dt], [x_next, S_next], names + ["dt"],
                       ["x_next", "S_next"])
