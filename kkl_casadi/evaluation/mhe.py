"""Moving-horizon estimation with CasADi and IPOPT: what an estimation engineer tries next.

:class:`MHE` solves, after every measurement ``y_k``, the least-squares problem over the last
``N`` samples ``j₀ = k − N + 1, ..., k`` of the sampled plant ``x_{j+1} = F(x_j) + w_j``
(``F`` the RK4 step of ``f`` over dt, the same discretisation as every other observer)::

    min_{x_{j₀}, w}  |x_{j₀} − x̄_{j₀}|²_{Π_{j₀}⁻¹} + Σ_{j=j₀}^{k} |y_j − h(x_j)|²_{R_d⁻¹}
                     + Σ_{j=j₀}^{k−1} |w_j|²_{Q_d⁻¹},

with ``(Q_d, R_d) = (Q dt, R / dt)`` (:func:`~.baselines.discrete_weights`) and the arrival
cost of the *filtering* update (Rao, Rawlings & Lee 2001): ``x̄_{j₀} = F(x̂_{j₀−1|j₀−1})`` is the
one-step prediction of the estimate the MHE made at ``j₀ − 1``, and ``Π`` follows the EKF
covariance recursion along the MHE's estimates.  On a linear plant with Gaussian noise this
arrival cost is exact and the MHE is the Kalman filter for every window length — the property
its test checks.  The NLP (single shooting, unconstrained) is built once per window length as
a ``casadi.nlpsol`` with IPOPT, which ships with casadi, and warm-started from the previous
window.  The estimate reported at ``t_k`` is ``x̂_{k|k}``, the last state of the window that
ends with ``y_k`` (the sample alignment of every observer of the protocol).  A
system with known inputs uses ``F(x_j, u_j)`` and ``h(x_j, u_j)`` with the input held over
each step, the window's inputs being parameters of the NLP.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np
import torch

from ..errors import ConfigError, SystemDefinitionError
from ..observer import Observer, sample_steps
from ..weights import weight_matrix
from .baselines import discrete_weights
from .inputs import check_input

Tensor = torch.Tensor

__all__ = ["MHE"]


def _rk4_expr(f, x, dt: float):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


class MHE(Observer):
    """Moving-horizon estimator (module docstring), solved with IPOPT at every sample.

    Parameters
    ----------
    system : SymbolicSystem
        Its CasADi ``f`` and ``h`` build the NLP.
    Q : scalar, diagonal or ``(nx, nx)`` matrix, positive definite (the process-noise weight
        enters as Q_d⁻¹)
    R : scalar, diagonal or ``(ny, ny)`` matrix, positive definite
    horizon : int, default 10
        Window length N in samples (the first windows grow from 1 to N).
    S0 : ``(nx, nx)``, default identity: the arrival covariance of the first window.
    ipopt : dict, optional
        IPOPT options (``ipopt.`` prefix not needed), e.g. ``{"tol": 1e-10}``.
    name : str, default ``"mhe"``

    Attributes
    ----------
    seconds_per_step : float or None
        Mean wall time of one solve in the last :meth:`simulate`.
    failures : int
        Solves in the last :meth:`simulate` where IPOPT did not report success (the last
        iterate is used).
    """

    def __init__(self, system: Any, Q: Any = 1.0, R: Any = 1.0, *, horizon: int = 10,
                 S0: Any = None, ipopt: dict | None = None, name: str = "mhe"):
        for key in ("f", "h", "A", "C", "nx", "ny"):
            if not hasattr(system, key):
                raise SystemDefinitionError(f"MHE needs a SymbolicSystem (CasADi f and h), got "
                                            f"{type(system).__name__}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or \
                horizon < 1:
            raise ConfigError(f"MHE horizon must be a positive integer (samples), got "
                              f"{horizon!r}")
        self.system, self.name = system, name
        self.nx, self.ny = int(system.nx), int(system.ny)
        self.nu = int(getattr(system, "nu", 0) or 0)
        self.Q = weight_matrix(Q, self.nx, "Q", definite=True)
        self.R = weight_matrix(R, self.ny, "R", definite=True)
        self.S0 = weight_matrix(np.eye(self.nx) if S0 is None else S0, self.nx, "S0",
                                definite=True)
        self.horizon = int(horizon)
        opts = {"print_level": 0, "sb": "yes", "max_iter": 200}
        opts.update(ipopt or {})
        self._opts = {"ipopt": opts, "print_time": False}
        self._dt = None
        self._solvers: dict[int, ca.Function] = {}
        self.seconds_per_step: float | None = None
        self.failures = 0

    # ------------------------------------------------------------------ the NLPs
    def _bind(self, dt: float) -> None:
        if self._dt == dt:
            return
        nx, sysm = self.nx, self.system
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", self.nu)          # held over the step (empty without inputs)
        if self.nu:
            Fx = _rk4_expr(lambda v: sysm.f(v, u), x, dt)
            self._h = lambda v, uk: sysm.h(v, uk)
            self._Cx = lambda v, uk: sysm.C(v, uk)
        else:
            Fx = _rk4_expr(sysm.f, x, dt)
            self._h = lambda v, uk: sysm.h(v)
            self._Cx = lambda v, uk: sysm.C(v)
        self._F = ca.Function("F", [x, u], [Fx])
        self._Phi = ca.Function("Phi", [x, u], [ca.jacobian(Fx, x)])
        Qd, Rd = discrete_weights(self.Q, self.R, dt)
        self._Qd, self._Rd = Qd, Rd
        self._LQ = np.linalg.cholesky(np.linalg.inv(Qd))   # |w|²_{Q_d⁻¹} = |L_Qᵀ w|²
        self._LR = np.linalg.cholesky(np.linalg.inv(Rd))
        self._dt, self._solvers = dt, {}

    def _solver(self, L: int) -> ca.Function:
        if L in self._solvers:
            return self._solvers[L]
        nx, ny = self.nx, self.ny
        x0 = ca.SX.sym("x0", nx)
        w = ca.SX.sym("w", nx, max(L - 1, 0))
        xbar = ca.SX.sym("xbar", nx)
        Lp = ca.SX.sym("Lp", nx, nx)            # Cholesky factor of Π⁻¹: |Lpᵀ(x0 − x̄)|²
        Y = ca.SX.sym("Y", ny, L)
        U = ca.SX.sym("U", self.nu, L)
        LQ, LR = ca.DM(self._LQ), ca.DM(self._LR)
        xs = [x0]
        for j in range(L - 1):
            xs.append(self._F(xs[-1], U[:, j]) + w[:, j])
        res = [ca.mtimes(Lp.T, x0 - xbar)]
        res += [ca.mtimes(LR.T, Y[:, j] - self._h(xs[j], U[:, j])) for j in range(L)]
        res += [ca.mtimes(LQ.T, w[:, j]) for j in range(L - 1)]
        r = ca.vertcat(*res)
        nlp = {"x": ca.vertcat(x0, ca.vec(w)),
               "p": ca.vertcat(xbar, ca.vec(Lp), ca.vec(Y), ca.vec(U)), "f": ca.dot(r, r)}
        solver = ca.nlpsol(f"mhe{L}", "ipopt", nlp, self._opts)
        last = ca.Function("last", [nlp["x"], U], [xs[-1]])
        self._solvers[L] = (solver, last)
        return self._solvers[L]

    # ------------------------------------------------------------------ the filter
    def _one(self, y: np.ndarray, xhat0: np.ndarray, dt: float, u: np.ndarray) -> np.ndarray:
        K, nx, N = y.shape[0], self.nx, self.horizon
        pred = np.empty((K, nx))
        Ppred = np.empty((K, nx, nx))
        est = np.full((K, nx), np.nan)     # x̂_{k|k}, the last state of window k
        pred[0], Ppred[0] = xhat0, self.S0
        guess = None
        for k in range(K):
            L = min(k + 1, N)
            j0 = k - L + 1
            solver, last = self._solver(L)
            Pi = Ppred[j0]
            Lp = np.linalg.cholesky(np.linalg.inv(0.5 * (Pi + Pi.T)))
            p = np.concatenate([pred[j0], Lp.ravel(order="F"), y[j0:k + 1].T.ravel(order="F"),
                                u[j0:k + 1].T.ravel(order="F")])
            if guess is None or guess.size != nx * L:
                guess = np.concatenate([pred[j0], np.zeros(nx * (L - 1))])
            sol = solver(x0=guess, p=p)
            if not solver.stats()["success"]:
                self.failures += 1
            v = np.array(sol["x"], dtype=float).ravel()
            xk = np.array(last(v, u[j0:k + 1].T), dtype=float).ravel()
            if not np.all(np.isfinite(xk)):
                break
            est[k] = xk
            if k + 1 == K:
                break
            # filtering arrival cost: EKF covariance recursion along the estimates
            H = np.array(self._Cx(xk, u[k]), dtype=float)
            P = Ppred[k]
            Sy = H @ P @ H.T + self._Rd
            G = np.linalg.solve(Sy, H @ P).T
            P = P - G @ Sy @ G.T
            Phi = np.array(self._Phi(xk, u[k]), dtype=float)
            pred[k + 1] = np.array(self._F(xk, u[k]), dtype=float).ravel()
            Ppred[k + 1] = Phi @ P @ Phi.T + self._Qd
            # warm start of the next window: shift by one sample when the window is full
            if L == N and N > 1:
                x1 = np.array(self._F(v[:nx], u[j0]), dtype=float).ravel() + v[nx:2 * nx]
                guess = np.concatenate([x1, v[2 * nx:], np.zeros(nx)])
            elif L < N:
                guess = np.concatenate([v, np.zeros(nx)])
            else:
                guess = None
        return est

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """Run the MHE on every trajectory (a Python loop over IPOPT solves; CPU); ``u`` the
        known input ``(B, K, nu)`` of a system with inputs."""
        self.check_inputs(y, xhat0, dt)
        steps = sample_steps(dt, y.shape[1], who=self.name)
        if not isinstance(steps, float):
            if max(steps) - min(steps) > 1e-9 * max(steps):
                raise ConfigError(f"{self.name}: the MHE needs one sample period (its NLPs are "
                                  "built for one RK4 step); these steps range from "
                                  f"{min(steps):g} to {max(steps):g}: resample the recording "
                                  "or leave the MHE out")
            steps = steps[0]
        dt = steps
        u = check_input(self.system, u, y.shape[0], y.shape[1], like=y)
        self._bind(float(dt))
        yn = y.detach().cpu().double().numpy()
        un = (np.zeros(yn.shape[:2] + (0,)) if u is None
              else u.detach().cpu().double().numpy())
        x0 = xhat0.detach().cpu().double().numpy()
        self.failures = 0
        t0 = time.perf_counter()
        out = np.stack([self._one(yn[b], x0[b], float(dt), un[b]) for b in range(yn.shape[0])])
        self.seconds_per_step = (time.perf_counter() - t0) / max(1, yn.shape[0] * yn.shape[1])
        return torch.as_tensor(out, dtype=xhat0.dtype, device=xhat0.device)
