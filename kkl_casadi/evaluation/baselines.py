"""Observers behind one interface.

An observer maps a measurement sequence to a state-estimate sequence:

``observer.simulate(y, xhat0, dt) -> xhat``

* ``y``: Tensor ``(B, N, ny)``, the measurements y_0 ... y_{N-1} at t_k = k·dt (``dt`` may be the
  N − 1 step lengths of a recording, :func:`~kkl_casadi.observer.sample_steps`);
* ``xhat0``: Tensor ``(B, nx)``, the initial guess at t_0, before y_0 (a KKL observer starts at
  z_0 = T̂(x̂_0));
* returns Tensor ``(B, N, nx)``: x̂(t_0) ... x̂(t_{N-1}), the estimate at t_k from y_0 ... y_k
  (the sample alignment of docs/design.md).

The sampled-data filters (:class:`EKF`, :class:`UKF`, the MHE) return x̂_{k|k}, the estimate
updated with y_k; the continuous-time observers (:class:`OpenLoop`, :class:`PGain`,
:class:`EKFContinuous`) start at x̂(t_0) = x̂_0 and integrate each step [t_k, t_{k+1}] with RK4
once y_{k+1} has arrived, y linear between y_k and y_{k+1}
(:func:`~kkl_casadi.integrate.rollout_sampled`).  A known input ``u (B, N, nu)`` is held over
each step (``u_k`` on [t_k, t_{k+1}], as the plant receives it).

Adding an observer is one subclass of :class:`Observer` that implements ``simulate``.  The
baselines of docs/design.md live here: :class:`OpenLoop` (``open_loop``), the sampled-data
:class:`EKF` (``ekf``), the continuous-time :class:`EKFContinuous` (``ekf_ct``),
:class:`PGain` (``pgain``) and the sampled-data :class:`UKF` (``ukf``); the moving-horizon
estimator is :class:`kkl_casadi.evaluation.mhe.MHE`; the learned KKL observers live with
stage 2.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import torch

from ..device import torch_threads
from ..errors import ConfigError, SystemDefinitionError
from ..integrate import rk4_step
from ..observer import Observer, sample_steps, step_at, torch_model
from ..weights import weight_matrix
from .inputs import check_input

Tensor = torch.Tensor

__all__ = ["EKF", "EKFContinuous", "Observer", "OpenLoop", "PGain", "UKF",
           "discrete_weights", "unscented_weights"]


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
        self.nu = int(getattr(system, "nu", 0) or 0)
        self.system = system
        self.name = name
        self.requires_grad = False  # set True to differentiate through simulate()

    def _input(self, y: Tensor, u: Tensor | None) -> Tensor | None:
        return check_input(self.system, u, y.shape[0], y.shape[1], like=y)

    def _fh(self, what: str = "f"):
        """The model's ``f``/``h``/``A``/``C`` as functions of ``(x, u_k)`` (``u_k`` ignored
        without inputs)."""
        fun = getattr(self.model, what)
        return fun if self.nu else (lambda x, _u: fun(x))

    def _run(self, rhs, y: Tensor, x0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """``rhs(x, (y, u))`` integrated through the samples: x̂(t_0) = x0, then one RK4 step
        per interval (of length ``dt`` or ``dt[k]``) with y linear from y_k to y_{k+1} and u_k
        held; ``(B, N, nx)``."""
        xs = torch.empty((x0.shape[0], y.shape[1], x0.shape[-1]), dtype=x0.dtype,
                         device=x0.device)
        xs[:, 0] = x0
        x = x0
        steps = sample_steps(dt, y.shape[1], who=self.name)
        for k in range(y.shape[1] - 1):
            uk = None if u is None else u[:, k]
            x = rk4_step(rhs, x, (y[:, k], uk), step_at(steps, k), u_next=(y[:, k + 1], uk))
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

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """RK4 of ``x̂' = f(x̂)`` (``f(x̂, u_k)`` with inputs) from ``xhat0`` through the ``N``
        sample times of ``y`` (``y`` itself is not used)."""
        self.check_inputs(y, xhat0, dt)
        u = self._input(y, u)
        f = self._fh("f")
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            return self._run(lambda x, yu: f(x, yu[1]), y, xhat0, dt, u)


@contextlib.contextmanager
def _one_thread(device):
    """Run tiny batched factorizations on one CPU thread: on a (B, n, n) batch of a few 4 × 4
    matrices torch's threaded Cholesky and solve cost milliseconds (thread start-up and, on a
    busy machine, oversubscription) against microseconds on one thread."""
    if torch.device(device).type != "cpu":
        yield
        return
    with torch_threads(1):
        yield


class _CovFilter(_ModelObserver):
    """A filter that also returns its covariance (``simulate_with_cov``)."""

    last_cov: Tensor | None = None

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """Run the filter and return ``xhat`` ``(B, N, nx)`` (``S`` kept in ``last_cov``)."""
        xs, Ss = self.simulate_with_cov(y, xhat0, dt, u)
        self.last_cov = Ss
        return xs


class _Weighted(_CovFilter):
    """The weights ``Q``, ``R``, ``S0`` of a filter, checked, and the Jacobians it needs."""

    def __init__(self, system: Any, Q: Any, R: Any, S0: Any, name: str,
                 jacobians: tuple[str, ...] = ("A", "C")):
        super().__init__(system, name)
        for key in jacobians:
            if not callable(getattr(self.model, key, None)):
                raise SystemDefinitionError(
                    f"{type(self).__name__} needs the Jacobian {key} of the model")
        self.Q = weight_matrix(Q, self.nx, "Q", definite=False)
        self.R = weight_matrix(R, self.ny, "R", definite=True)
        self.S0 = weight_matrix(np.eye(self.nx) if S0 is None else S0, self.nx, "S0",
                                definite=True)
        self.R_inv = np.linalg.inv(self.R)
        self.R_inv = 0.5 * (self.R_inv + self.R_inv.T)
        self.last_cov: Tensor | None = None

    def _start(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None):
        """Checked arguments and the empty outputs ``(u, xs, Ss, S0)``."""
        self.check_inputs(y, xhat0, dt)
        u = self._input(y, u)
        B, N, nx = y.shape[0], y.shape[1], self.nx
        dtype, device = xhat0.dtype, xhat0.device
        xs = torch.empty((B, N, nx), dtype=dtype, device=device)
        Ss = torch.empty((B, N, nx, nx), dtype=dtype, device=device)
        S = torch.as_tensor(self.S0, dtype=dtype, device=device).expand(B, nx, nx).clone()
        return u, xs, Ss, S


class EKF(_Weighted):
    """Sampled-data (continuous–discrete) extended Kalman filter with the weights Q, R of the
    KKL design (``ekf``).

    At every sample t_k, the measurement update with ``y_k``, then the prediction to t_{k+1}
    through the RK4 step ``F`` of ``f`` and its Jacobian ``Φ = ∂F/∂x``:

    .. math::

        K_k = S C^\\top (C S C^\\top + R_d)^{-1}, \\quad
        \\hat x_{k|k} = \\hat x + K_k (y_k - h(\\hat x)), \\quad
        S_{k|k} = (I - K_k C) S (I - K_k C)^\\top + K_k R_d K_k^\\top,

        \\hat x_{k+1} = F(\\hat x_{k|k}), \\qquad S_{k+1} = Φ S_{k|k} Φ^\\top + Q_d,

    with ``C = ∂h/∂x`` at the predicted ``x̂``, ``(Q_d, R_d) = (Q dt, R / dt)``
    (:func:`discrete_weights`; with irregular steps, the step's own dt, the update at t_k
    weighed with the dt of the step that follows it), ``x̂_0 = xhat0`` and ``S_0 = S0``
    (default ``I``). ``Φ`` is the RK4 step of the variational equation ``Φ' = A(x)Φ``,
    ``Φ(0) = I``, taken jointly with the state: exactly the Jacobian of the RK4 map ``F``.
    On a linear plant this is the discrete Kalman filter of the RK4 transition matrix.
    :meth:`simulate` returns ``x̂_{k|k}``, the estimate at t_k from ``y_0 … y_k``; with known
    inputs ``u_k`` is held over [t_k, t_{k+1}] and enters ``h(x, u_k)``.

    Parameters
    ----------
    system : SymbolicSystem (or torch model with ``f, h, A, C`` and ``nx, ny``)
    Q : scalar, diagonal or ``(nx, nx)`` matrix, positive semidefinite
    R : scalar, diagonal or ``(ny, ny)`` matrix, positive definite
    S0 : ``(nx, nx)`` matrix, positive definite, default identity
    name : str, default ``"ekf"``

    See Also
    --------
    EKFContinuous : the continuous-time (Kalman–Bucy) form, ``ekf_ct``.
    """

    def __init__(self, system: Any, Q: Any = 1.0, R: Any = 1.0, *, S0: Any = None,
                 name: str = "ekf"):
        super().__init__(system, Q, R, S0, name)

    def simulate_with_cov(self, y: Tensor, xhat0: Tensor, dt: float,
                          u: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Run the filter; return ``x̂_{k|k}`` ``(B, N, nx)`` and ``S_{k|k}``
        ``(B, N, nx, nx)``."""
        u, xs, Ss, S = self._start(y, xhat0, dt, u)
        dtype, device = xhat0.dtype, xhat0.device
        steps = sample_steps(dt, y.shape[1], who=self.name)
        Qd_all, Rd_all = _step_weights(self.Q, self.R, steps, y.shape[1], dtype, device)
        f, h, A, C = (self._fh(k) for k in ("f", "h", "A", "C"))
        eye = torch.eye(self.nx, dtype=dtype, device=device)

        def variational(xp, uk):            # (x' = f(x), Φ' = A(x) Φ)
            x_, P_ = xp
            return f(x_, uk), A(x_, uk) @ P_

        x = xhat0
        N = y.shape[1]
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()), \
                _one_thread(device):
            for k in range(N):
                uk = None if u is None else u[:, k]
                hk = step_at(steps, k)
                Qd, Rd = Qd_all[k], Rd_all[k]
                Ck = C(x, uk)                                    # update with y_k
                CS = Ck @ S
                Syy = CS @ Ck.transpose(-1, -2) + Rd
                gain = torch.linalg.solve(Syy, CS).transpose(-1, -2)
                x = x + (gain @ (y[:, k] - h(x, uk)).unsqueeze(-1)).squeeze(-1)
                IKC = eye - gain @ Ck
                S = IKC @ S @ IKC.transpose(-1, -2) + gain @ Rd @ gain.transpose(-1, -2)
                S = 0.5 * (S + S.transpose(-1, -2))
                xs[:, k], Ss[:, k] = x, S
                if k + 1 < N:                                    # prediction to t_{k+1}
                    Phi0 = eye.expand_as(S)
                    x, Phi = rk4_step(variational, (x, Phi0), uk, hk)
                    S = Phi @ S @ Phi.transpose(-1, -2) + Qd
                    S = 0.5 * (S + S.transpose(-1, -2))
        return xs, Ss


class EKFContinuous(_Weighted):
    """Continuous-time extended Kalman filter (Kalman–Bucy form) with the weights Q, R of the
    KKL design (``ekf_ct``).

    .. math::

        \\dot{\\hat x} = f(\\hat x) + S C(\\hat x)^\\top R^{-1} (y - h(\\hat x)), \\qquad
        \\dot S = A(\\hat x) S + S A(\\hat x)^\\top + Q - S C(\\hat x)^\\top R^{-1} C(\\hat x) S,

    with ``S(0) = S0`` (default ``I``), ``A = ∂f/∂x`` and ``C = ∂h/∂x`` the exported CasADi
    Jacobians, and one joint RK4 step on ``(x̂, S)`` per interval [t_k, t_{k+1}] once y_{k+1}
    has arrived, y linear between the two samples (the causal scheme of the continuous-time
    observers; no lag of a held sample).  ``S`` is the error covariance, i.e. the inverse of
    the information matrix ``P`` of eq:PDRE; on a linear plant this is the Kalman–Bucy filter
    and ``S`` tends to the ARE solution.

    Parameters
    ----------
    system : SymbolicSystem (or torch model with ``f, h, A, C`` and ``nx, ny``)
    Q, R, S0 : as for :class:`EKF`
    name : str, default ``"ekf_ct"``
    """

    def __init__(self, system: Any, Q: Any = 1.0, R: Any = 1.0, *, S0: Any = None,
                 name: str = "ekf_ct"):
        super().__init__(system, Q, R, S0, name)

    def rhs(self, x: Tensor, S: Tensor, y: Tensor, Q: Tensor, R_inv: Tensor,
            u: Tensor | None = None):
        """Right-hand side ``(x̂', Ṡ)`` of the EKF at ``(x̂, S)`` with measurement ``y`` (and
        the known input ``u``: ``f(x̂, u)``, ``A(x̂, u)``, ``h(x̂, u)``, ``C(x̂, u)``)."""
        f, h, A, C = (self._fh(k) for k in ("f", "h", "A", "C"))
        Ax = A(x, u)
        Cx = C(x, u)
        SCt = S @ Cx.transpose(-1, -2)              # (B, nx, ny)
        gain = SCt @ R_inv                           # S Cᵀ R⁻¹
        dx = f(x, u) + (gain @ (y - h(x, u)).unsqueeze(-1)).squeeze(-1)
        AS = Ax @ S
        dS = AS + AS.transpose(-1, -2) + Q - gain @ SCt.transpose(-1, -2)
        return dx, dS

    def simulate_with_cov(self, y: Tensor, xhat0: Tensor, dt: float,
                          u: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Run the EKF; return ``xhat`` ``(B, N, nx)`` and ``S`` ``(B, N, nx, nx)``."""
        u, xs, Ss, S = self._start(y, xhat0, dt, u)
        dtype, device = xhat0.dtype, xhat0.device
        Q = torch.as_tensor(self.Q, dtype=dtype, device=device)
        R_inv = torch.as_tensor(self.R_inv, dtype=dtype, device=device)
        steps = sample_steps(dt, y.shape[1], who=self.name)
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            x = xhat0
            xs[:, 0], Ss[:, 0] = x, S

            def joint(xs_, yu):
                return self.rhs(xs_[0], xs_[1], yu[0], Q, R_inv, yu[1])

            for k in range(y.shape[1] - 1):
                uk = None if u is None else u[:, k]
                x, S = rk4_step(joint, (x, S), (y[:, k], uk), step_at(steps, k),
                                u_next=(y[:, k + 1], uk))   # y linear on [t_k, t_k+1]
                S = 0.5 * (S + S.transpose(-1, -2))   # remove rounding asymmetry
                xs[:, k + 1], Ss[:, k + 1] = x, S
        return xs, Ss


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
        it must accept the dtype/device of ``xhat0`` (e.g. call ``.double()`` on a module).
        For a system with known inputs it maps the joint point ``(x, u) (..., nx + nu)``
        (stage 1 with the input frozen: the quasi-static gain ``P̂⁻¹(x̂, u)``).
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

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """RK4 of the P̂⁻¹-gain observer from ``xhat0`` through the samples (y linear between
        y_k and y_{k+1}, ``u_k`` held on each step); with inputs the gain is ``P̂⁻¹(x̂, u_k)``
        of the joint point."""
        self.check_inputs(y, xhat0, dt)
        u = self._input(y, u)
        f, h, C = (self._fh(k) for k in ("f", "h", "C"))
        R_inv = torch.as_tensor(self.R_inv, dtype=xhat0.dtype, device=xhat0.device)

        def info(x, uk):
            return self.info_inv(x if uk is None else torch.cat([x, uk], -1))

        with torch.no_grad():
            p = info(xhat0[:1], None if u is None else u[:1, 0])
        if not isinstance(p, torch.Tensor) or p.shape[-2:] != (self.nx, self.nx):
            raise ConfigError(f"info_inv must return (..., {self.nx}, {self.nx}), got "
                              f"{getattr(p, 'shape', type(p))}")

        def rhs(x, yu):
            yk, uk = yu
            Ct = C(x, uk).transpose(-1, -2)
            innov = (R_inv @ (yk - h(x, uk)).unsqueeze(-1))
            return f(x, uk) + (info(x, uk) @ (Ct @ innov)).squeeze(-1)

        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()):
            return self._run(rhs, y, xhat0, dt, u)


def discrete_weights(Q: np.ndarray, R: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Sampled-data equivalents of the continuous weights: ``Q_d = Q dt``, ``R_d = R / dt``.

    Q and R of eq:PDRE are the spectral densities of white process and measurement noise; over
    a step dt the process noise accumulates a covariance ``Q dt`` and a sample of a measurement
    averaged over dt has covariance ``R / dt`` (first order in dt).  The sampled-data filters
    (:class:`EKF`, :class:`UKF`, :class:`~kkl_casadi.evaluation.mhe.MHE`) use them, so that
    they weigh model and data as the continuous-time filter with the same Q, R does.
    """
    return np.asarray(Q, float) * dt, np.asarray(R, float) / dt


def _step_weights(Q: np.ndarray, R: np.ndarray, steps: float | list[float], n_samples: int,
                  dtype, device) -> tuple[Tensor, Tensor]:
    """``(Q_d, R_d)`` of :func:`discrete_weights` for every sample at once, as tensors
    ``(N, nx, nx)``, ``(N, ny, ny)`` (one pair, broadcast, for a uniform dt): the entry k for
    the update at t_k and the prediction to t_{k+1}, with the dt of the step that follows t_k
    (the last sample that of the step before, :func:`~kkl_casadi.observer.step_at`)."""
    h = torch.as_tensor([step_at(steps, k) for k in range(n_samples)]
                        if not isinstance(steps, float) else [steps], dtype=torch.float64)
    Qt, Rt = torch.as_tensor(Q, dtype=torch.float64), torch.as_tensor(R, dtype=torch.float64)
    # discrete_weights for every step, in float64, then in the filter's dtype
    Qd = (Qt * h[:, None, None]).to(dtype=dtype, device=device)
    Rd = (Rt / h[:, None, None]).to(dtype=dtype, device=device)
    if Qd.shape[0] == 1:
        Qd, Rd = Qd.expand(n_samples, *Qt.shape), Rd.expand(n_samples, *Rt.shape)
    return Qd, Rd


def unscented_weights(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0
                      ) -> tuple[float, np.ndarray, np.ndarray]:
    """``(n + λ, Wm, Wc)`` of the scaled unscented transform of an ``n``-dimensional state
    (Wan & van der Merwe): ``λ = α²(n + κ) − n``, ``Wm₀ = λ/(n + λ)``,
    ``Wc₀ = Wm₀ + 1 − α² + β``, ``Wmᵢ = Wcᵢ = 1/(2(n + λ))`` for the 2n other points.

    Raises
    ------
    ConfigError
        ``alpha ≤ 0`` or ``n + λ ≤ 0``."""
    lam = alpha ** 2 * (n + kappa) - n
    if not (alpha > 0 and n + lam > 0):
        raise ConfigError(f"UKF: need alpha > 0 and n + λ > 0 (λ = α²(n + κ) − n = {lam:g} "
                          f"for n = {n}); raise kappa or alpha")
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha ** 2 + beta
    return n + lam, wm, wc


class UKF(_CovFilter):
    """Unscented Kalman filter on the sampled plant, with the same Q, R as the EKF.

    At every sample ``t_k``: the measurement update with ``y_k`` (:meth:`simulate` returns this
    ``x̂_{k|k}``), then the time update through
    the RK4 step ``F`` of ``f`` over dt (the sigma points are propagated through ``F``
    exactly; no Jacobian is used)::

        χ = x̂ ± columns of √((n + λ) S),    ŷ = Σ Wm h(χ),  P_yy = Σ Wc (h(χ) − ŷ)(·)ᵀ + R_d,
        P_xy = Σ Wc (χ − x̂)(h(χ) − ŷ)ᵀ,     K = P_xy P_yy⁻¹,  x̂⁺ = x̂ + K (y_k − ŷ),
        S⁺ = S − K P_yy Kᵀ;  then  x̂(t_{k+1}) = Σ Wm F(χ⁺),  S = Σ Wc (F(χ⁺) − x̂)(·)ᵀ + Q_d,

    with ``λ = α²(n + κ) − n``, ``Wm₀ = λ/(n + λ)``, ``Wc₀ = Wm₀ + 1 − α² + β``,
    ``Wmᵢ = Wcᵢ = 1/(2(n + λ))`` (Wan & van der Merwe's scaled transform) and
    ``(Q_d, R_d)`` from :func:`discrete_weights`.  On a linear plant the unscented transform
    is exact, so this is the discrete Kalman filter of the RK4 transition matrix.  With known
    inputs, ``h(χ, u_k)`` and ``F(χ, u_k)`` with ``u_k`` held over the step.

    On a strongly nonlinear drift with a large S (Van der Pol with Q = I) the sigma-point mean
    of ``F`` lags the propagated mean and damps the predicted orbit, so this filter is then
    well behind the EKF (docs/results.md, "The UKF on Van der Pol").

    Parameters
    ----------
    system : SymbolicSystem (or torch model with ``f, h`` and ``nx, ny``)
    Q, R : weights as for :class:`EKF` (the same ``Q_d``, ``R_d``)
    S0 : ``(nx, nx)``, default identity
    alpha, beta, kappa : float
        Spread of the sigma points (default 1, 2, 0: ``λ = 0``, all weights ≥ 0 but Wc₀).
    name : str, default ``"ukf"``
    """

    def __init__(self, system: Any, Q: Any = 1.0, R: Any = 1.0, *, S0: Any = None,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0, name: str = "ukf"):
        super().__init__(system, name)
        self.Q = weight_matrix(Q, self.nx, "Q", definite=False)
        self.R = weight_matrix(R, self.ny, "R", definite=True)
        self.S0 = weight_matrix(np.eye(self.nx) if S0 is None else S0, self.nx, "S0",
                                definite=True)
        self.c, self.wm, self.wc = unscented_weights(self.nx, alpha, beta, kappa)
        self.spread = {"alpha": float(alpha), "beta": float(beta), "kappa": float(kappa)}
        self.last_cov: Tensor | None = None

    def _sigma(self, x: Tensor, S: Tensor) -> Tensor:
        """``(B, 2n+1, n)`` sigma points of ``(x, S)``; a factor of the symmetric part of S
        (an eigenvalue-clamped one where S lost definiteness to rounding)."""
        S = 0.5 * (S + S.transpose(-1, -2))
        finite = torch.isfinite(S).all(-1).all(-1)
        S = torch.where(finite[:, None, None], S, torch.eye(S.shape[-1], dtype=S.dtype,
                                                             device=S.device))
        L, info = torch.linalg.cholesky_ex(self.c * S)
        bad = (info != 0) & finite
        if bool(bad.any()):
            w, V = torch.linalg.eigh(self.c * S[bad])
            L = L.clone()
            L[bad] = V * w.clamp_min(0.0).sqrt().unsqueeze(-2)
        # a filter whose covariance is no longer finite has diverged: its points are NaN
        L = torch.where(finite[:, None, None], L, torch.full_like(L, math.nan))
        cols = L.transpose(-1, -2)                      # rows = columns of the factor
        return torch.cat([x.unsqueeze(1), x.unsqueeze(1) + cols, x.unsqueeze(1) - cols], 1)

    def simulate_with_cov(self, y: Tensor, xhat0: Tensor, dt: float,
                          u: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Run the UKF; return ``x̂_{k|k}`` ``(B, N, nx)`` and ``S_{k|k}`` ``(B, N, nx, nx)``."""
        self.check_inputs(y, xhat0, dt)
        u = self._input(y, u)
        B, K, n = y.shape[0], y.shape[1], self.nx
        dtype, device = xhat0.dtype, xhat0.device
        steps = sample_steps(dt, K, who=self.name)
        Qd_all, Rd_all = _step_weights(self.Q, self.R, steps, K, dtype, device)
        wm = torch.as_tensor(self.wm, dtype=dtype, device=device)
        wc = torch.as_tensor(self.wc, dtype=dtype, device=device)
        f, h = self._fh("f"), self._fh("h")

        def mean_cov(pts):
            m = torch.einsum("j,bjn->bn", wm, pts)
            d = pts - m.unsqueeze(1)
            return m, d, torch.einsum("j,bjn,bjm->bnm", wc, d, d)

        x = xhat0
        S = torch.as_tensor(self.S0, dtype=dtype, device=device).expand(B, n, n).clone()
        xs = torch.empty((B, K, n), dtype=dtype, device=device)
        Ss = torch.empty((B, K, n, n), dtype=dtype, device=device)
        with torch.set_grad_enabled(self.requires_grad and torch.is_grad_enabled()), \
                _one_thread(device):
            for k in range(K):
                uk = None if u is None else u[:, k, None].expand(B, 2 * n + 1, self.nu)
                hk = step_at(steps, k)
                Qd, Rd = Qd_all[k], Rd_all[k]
                chi = self._sigma(x, S)                                  # update with y_k
                yhat, dy, Pyy = mean_cov(h(chi, uk))
                Pyy = Pyy + Rd
                Pxy = torch.einsum("j,bjn,bjm->bnm", wc, chi - x.unsqueeze(1), dy)
                gain = torch.linalg.solve(Pyy, Pxy.transpose(-1, -2)).transpose(-1, -2)
                x = x + (gain @ (y[:, k] - yhat).unsqueeze(-1)).squeeze(-1)
                S = S - gain @ Pyy @ gain.transpose(-1, -2)
                S = 0.5 * (S + S.transpose(-1, -2))
                xs[:, k], Ss[:, k] = x, S                                # x̂_{k|k}
                if k + 1 == K:
                    break
                chi = self._sigma(x, S)                                  # time update
                chi = rk4_step(f, chi, uk, hk)
                x, _, S = mean_cov(chi)
                S = S + Qd
                S = 0.5 * (S + S.transpose(-1, -2))
        return xs, Ss

