"""Observers behind one interface.

An observer maps a measurement sequence to a state-estimate sequence:

``observer.simulate(y, xhat0, dt) -> xhat``

* ``y``: Tensor ``(B, K, ny)``, the measurements y_0 ... y_{K-1}; the step from t_k to
  t_{k+1} uses y_k only (zero-order hold, protocol of docs/design.md).
* ``xhat0``: Tensor ``(B, nx)``, the initial guess (a KKL observer starts at z_0 = T̂(x̂_0)).
* returns Tensor ``(B, K + 1, nx)``: x̂(t_0) ... x̂(t_K).

Adding an observer is one subclass of :class:`Observer` that implements ``simulate``.  The
baselines of docs/design.md live here: :class:`OpenLoop` (``open_loop``), :class:`EKF` (``ekf``) and
:class:`PGain` (``pgain``); the learned KKL observers live with stage 2.  All of them integrate
with classical RK4 and the measurement held over each step.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, SystemDefinitionError
from ..integrate import rk4_step
from ..observer import Observer, torch_model
from ..weights import weight_matrix

Tensor = torch.Tensor

__all__ = ["EKF", "Observer", "OpenLoop", "PGain"]


class _ModelObserver(Observer):
    """Common part of the model-based baselines: the torch model and its sizes."""

    def __init__(self, system: Any, name: str):
        self.model = torch_model(system)
        self.system_name = getattr(system, "name", None)
        nx = getattr(system, "nx", None)
        ny = getattr(system, "ny", None)
        if nx is None or ny is None:
            raise SystemDefinitionError(f"{system!r} must expose nx and ny")
        self.nx, self.ny = int(nx), int(ny)
        self.name = name
        self.requires_grad = False  # set True to differentiate through simulate()

    def _run(self, rhs, y: Tensor, x0: Tensor, dt: float) -> Tensor:
        xs = torch.empty((x0.shape[0], y.shape[1] + 1, x0.shape[-1]), dtype=x0.dtype,
                         device=x0.device)
        xs[:, 0] = x0
        x = x0
        for k in range(y.shape[1]):
            x = rk4_step(rhs, x, y[:, k], dt)
            xs[:, k + 1] = x
        return xs


class OpenLoop(_ModelObserver):
    """Open-loop simulation of the model, ``x̂' = f(x̂)`` (the measurement is ignored).

    Parameters
    ----------
    system : SymbolicSystem or torch model with ``f``, ``h`` (and ``nx``, ``ny``)
    name : str, default ``"open_loop"``
    """

    def __init__(self, system: Any, *, name: str = "open_loop"):
        super().__init__(system, name)

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """RK4 of ``x̂' = f(x̂)`` from ``xhat0`` over the ``K`` steps of ``y``."""
        self.check_inputs(y, xhat0, dt)
        f = self.model.f
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            return self._run(lambda x, _y: f(x), y, xhat0, dt)


class EKF(_ModelObserver):
    """Continuous-time extended Kalman filter with the same weights Q, R as the KKL design.

    .. math::

        \\dot{\\hat x} = f(\\hat x) + S C(\\hat x)^\\top R^{-1} (y - h(\\hat x)), \\qquad
        \\dot S = A(\\hat x) S + S A(\\hat x)^\\top + Q - S C(\\hat x)^\\top R^{-1} C(\\hat x) S,

    with ``S(0) = S0`` (default ``I``), ``A = ∂f/∂x`` and ``C = ∂h/∂x`` the exported CasADi
    Jacobians, and one joint RK4 step on ``(x̂, S)`` per sample with ``y_k`` held.  ``S`` is the
    error covariance, i.e. the inverse of the information matrix ``P`` of eq:PDRE; on a linear
    plant this is exactly the Kalman–Bucy filter and ``S`` tends to the ARE solution.

    Parameters
    ----------
    system : SymbolicSystem (or torch model with ``f, h, A, C`` and ``nx, ny``)
    Q : scalar, diagonal or ``(nx, nx)`` matrix, positive semidefinite
    R : scalar, diagonal or ``(ny, ny)`` matrix, positive definite
    S0 : ``(nx, nx)`` matrix, positive definite, default identity
    name : str, default ``"ekf"``
    """

    def __init__(self, system: Any, Q: Any = 1.0, R: Any = 1.0, *, S0: Any = None,
                 name: str = "ekf"):
        super().__init__(system, name)
        for key in ("A", "C"):
            if not callable(getattr(self.model, key, None)):
                raise SystemDefinitionError(f"EKF needs the Jacobian {key} of the model")
        self.Q = weight_matrix(Q, self.nx, "Q", definite=False)
        self.R = weight_matrix(R, self.ny, "R", definite=True)
        self.S0 = weight_matrix(np.eye(self.nx) if S0 is None else S0, self.nx, "S0",
                                definite=True)
        self.R_inv = np.linalg.inv(self.R)
        self.R_inv = 0.5 * (self.R_inv + self.R_inv.T)
        self.last_cov: Tensor | None = None

    def rhs(self, x: Tensor, S: Tensor, y: Tensor, Q: Tensor, R_inv: Tensor):
        """Right-hand side ``(x̂', Ṡ)`` of the EKF at ``(x̂, S)`` with measurement ``y``."""
        f, h, A, C = self.model.f, self.model.h, self.model.A, self.model.C
        Ax = A(x)
        Cx = C(x)
        SCt = S @ Cx.transpose(-1, -2)              # (B, nx, ny)
        gain = SCt @ R_inv                           # S Cᵀ R⁻¹
        dx = f(x) + (gain @ (y - h(x)).unsqueeze(-1)).squeeze(-1)
        AS = Ax @ S
        dS = AS + AS.transpose(-1, -2) + Q - gain @ SCt.transpose(-1, -2)
        return dx, dS

    def simulate_with_cov(self, y: Tensor, xhat0: Tensor, dt: float) -> tuple[Tensor, Tensor]:
        """Run the EKF; return ``xhat`` ``(B, K+1, nx)`` and ``S`` ``(B, K+1, nx, nx)``."""
        self.check_inputs(y, xhat0, dt)
        B, K = y.shape[0], y.shape[1]
        nx = self.nx
        dtype, device = xhat0.dtype, xhat0.device
        Q = torch.as_tensor(self.Q, dtype=dtype, device=device)
        R_inv = torch.as_tensor(self.R_inv, dtype=dtype, device=device)
        S = torch.as_tensor(self.S0, dtype=dtype, device=device).expand(B, nx, nx).clone()
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            xs = torch.empty((B, K + 1, nx), dtype=dtype, device=device)
            Ss = torch.empty((B, K + 1, nx, nx), dtype=dtype, device=device)
            x = xhat0
            xs[:, 0], Ss[:, 0] = x, S
            def joint(xs_, yk):
                return self.rhs(xs_[0], xs_[1], yk, Q, R_inv)

            for k in range(K):
                x, S = rk4_step(joint, (x, S), y[:, k], dt)  # one step on (x̂, S), y_k held
                S = 0.5 * (S + S.transpose(-1, -2))   # remove rounding asymmetry
                xs[:, k + 1], Ss[:, k + 1] = x, S
        return xs, Ss

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """Run the EKF and return ``xhat`` ``(B, K+1, nx)`` (``S`` kept in ``last_cov``)."""
        xs, Ss = self.simulate_with_cov(y, xhat0, dt)
        self.last_cov = Ss
        return xs


class PGain(_ModelObserver):
    """Observer with the learned inverse information matrix as gain (``pgain``).

    .. math::

        \\dot{\\hat x} = f(\\hat x) + \\hat P^{-1}(\\hat x) C(\\hat x)^\\top R^{-1}
        (y - h(\\hat x)),

    i.e. the first-order Mortensen observer eq:mortensen with ``∇²V`` replaced by the stage-1
    solution ``P̂`` of eq:PDRE (gain ``K_opt = P⁻¹CᵀR⁻¹``).

    Parameters
    ----------
    system : SymbolicSystem (or torch model with ``f, h, C`` and ``nx, ny``)
    info_inv : callable / ``nn.Module`` mapping ``x (..., nx)`` to ``P̂⁻¹(x) (..., nx, nx)``;
        it must accept the dtype/device of ``xhat0`` (e.g. call ``.double()`` on a module)
    R : scalar, diagonal or ``(ny, ny)`` matrix, positive definite (the R used in stage 1)
    name : str, default ``"pgain"``
    """

    def __init__(self, system: Any, info_inv: Any, R: Any = 1.0, *, name: str = "pgain"):
        super().__init__(system, name)
        if not callable(info_inv):
            raise ConfigError(f"info_inv must be a callable x -> P^-1(x), got {info_inv!r}")
        if not callable(getattr(self.model, "C", None)):
            raise SystemDefinitionError("PGain needs the Jacobian C of the model")
        self.info_inv = info_inv
        self.R = weight_matrix(R, self.ny, "R", definite=True)
        self.R_inv = np.linalg.inv(self.R)
        self.R_inv = 0.5 * (self.R_inv + self.R_inv.T)

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """RK4 of the P̂⁻¹-gain observer from ``xhat0`` with ``y_k`` held on each step."""
        self.check_inputs(y, xhat0, dt)
        f, h, C = self.model.f, self.model.h, self.model.C
        R_inv = torch.as_tensor(self.R_inv, dtype=xhat0.dtype, device=xhat0.device)
        with torch.no_grad():
            p = self.info_inv(xhat0[:1])
        if not isinstance(p, torch.Tensor) or p.shape[-2:] != (self.nx, self.nx):
            raise ConfigError(f"info_inv must return (..., {self.nx}, {self.nx}), got "
                              f"{getattr(p, 'shape', type(p))}")

        def rhs(x, yk):
            Ct = C(x).transpose(-1, -2)
            innov = (R_inv @ (yk - h(x)).unsqueeze(-1))
            return f(x) + (self.info_inv(x) @ (Ct @ innov)).squeeze(-1)

        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            return self._run(rhs, y, xhat0, dt)
