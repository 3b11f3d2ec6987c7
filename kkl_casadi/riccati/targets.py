"""Riccati targets: ``Π = P⁻¹`` integrated along characteristics (batched torch RK4),
the supervision of stage 1 where an equilibrium or an inflow boundary fixes the solution.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, DataError
from ..integrate import rk4_step
from .network import _as_domain
from .pdre import _as_matrix

Tensor = torch.Tensor


def _riccati_rhs(system_torch, x: Tensor, Pi: Tensor, Qm: Tensor, Rm: Tensor) -> Tensor:
    Ax, Cx = system_torch.A(x), system_torch.C(x)
    PiAt = Pi @ Ax.transpose(-1, -2)
    CtRinvC = Cx.transpose(-1, -2) @ torch.linalg.solve(Rm, Cx)
    return PiAt + PiAt.transpose(-1, -2) + Qm - Pi @ CtRinvC @ Pi


def riccati_targets(system_torch, x: Tensor, Q: Any, R: Any, *, domain,
                    equilibria: Sequence = (), pi0: Any = None, T: float = 20.0,
                    dt: float = 0.02, dx: float = 0.02, tol: float = 1e-2,
                    eq_radius: float = 1e-3) -> dict:
    """Supervision for stage 1: ``Π = P⁻¹`` along characteristics, batched torch RK4.

    Along every trajectory of ``f``, ``Π(t) = P⁻¹(x(t))`` obeys the forward Riccati ODE
    (eq:P_residual with ϱ = 0 read along ``f``)

    .. math::  \\dot Π = A(x) Π + Π A(x)^T + Q - Π C(x)^T R^{-1} C(x) Π .

    For every sample: (1) integrate ``ẋ = −f`` backward for up to ``T`` seconds, stopping where
    the trajectory would leave ``domain`` (an inflow point); (2) from the end point integrate
    ``(x, Π)`` forward for the same number of steps, starting from ``Π = S_e`` if the end point is
    within ``eq_radius`` (relative to the domain half-widths) of a detectable equilibrium ``x_e``
    with ARE solution ``S_e`` (then the value is exact), else from two starts ``pi0/2`` and
    ``2·pi0``.  The Riccati flow forgets its start exponentially and is monotone, so where the two
    runs agree to ``tol`` (relative Frobenius) the start has been forgotten (a measured burn-in)
    and their mean is kept; elsewhere (short history next to an inflow boundary, slow flow near a
    non-detectable equilibrium) the sample is marked invalid.  Both passes use the time change
    ``dt/ds = τ(x) = dt/(1 + dt·‖f(x)/w‖/dx)``
    (``w`` the domain half-widths), an exact reparametrisation that keeps each RK4 step below a
    fraction ``dx`` of the box where ``f`` is fast.  The forward pass ends where the discrete
    flow takes it (close to, not exactly at, the sample), and the pair is taken there.

    Parameters
    ----------
    system_torch : object with ``f``, ``A``, ``C`` (``SymbolicSystem.to_torch()``)
    x : Tensor ``(N, nx)``
        Samples (float64 recommended); for a system with inputs joint points ``(x, u)``
        ``(N, nx + nu)`` with :class:`~kkl_casadi.riccati.view.FrozenInputView` as
        ``system_torch`` (its ``f`` leaves ``u`` constant: the frozen-input characteristics).
    Q, R : ``(nx, nx)``, ``(ny, ny)`` tensors or arrays (already validated).
    domain : (lower, upper)
    equilibria : sequence of ``(x_e, S_e)`` pairs
        Detectable equilibria and their ARE solutions.
    pi0 : ``(nx, nx)``, optional
        Start value on inflow points (default: the first ``S_e``, else ``I``).
    T : float
        Longest backward time (s).
    dt, dx : float
        Largest time step; largest step relative to the domain half-widths.
    tol : float
        Agreement required between the two starts.
    eq_radius : float
        Distance (relative to the half-widths) at which a backward end point counts as "at"
        the equilibrium.

    Returns
    -------
    dict with ``x`` ``(N, nx)`` (end points), ``Pi`` ``(N, nx, nx)``, ``valid`` ``(N,)`` bool
    (exact start at an equilibrium, or start forgotten, and inside the domain), ``spread``
    ``(N,)`` (relative gap between the two starts), ``elapsed`` ``(N,)`` backward time,
    ``from_eq`` ``(N,)`` bool.
    """
    _check_arguments(x, T, dt, dx, tol, eq_radius)
    flow, eqs, pi0 = _setup(system_torch, x, Q, R, domain, equilibria, pi0, dt, dx)
    with torch.no_grad():
        s, t, steps = _backward(flow, x, T)
        P, from_eq = _starts(flow, s, pi0, eqs, eq_radius)
        s, P = _forward(flow, s, P, steps)
        Pi, spread, valid = _agreement(flow, s, P, from_eq, tol)
    return {"x": s, "Pi": Pi, "valid": valid, "spread": spread, "elapsed": t, "from_eq": from_eq}


@dataclass(frozen=True)
class _Flow:
    """The time-changed flows of one call: the plant, the box, the step limits, the weights."""

    system: Any
    lo: Tensor
    hi: Tensor
    half: Tensor
    nx: int
    dt: float
    dx: float
    Qm: Tensor
    Rm: Tensor

    def tau(self, s: Tensor) -> Tensor:
        """The time step ``dt/(1 + dt·‖f(s)/w‖/dx)`` of one unit of rescaled time at ``s``."""
        return self.dt / (1.0 + self.dt * torch.linalg.vector_norm(self.system.f(s) / self.half,
                                                                   dim=-1) / self.dx)

    def inside(self, s: Tensor) -> Tensor:
        """Which points lie in the domain (bounds included)."""
        return torch.all((s >= self.lo) & (s <= self.hi), dim=-1)

    def back(self, y: Sequence[Tensor]) -> list[Tensor]:
        """Right-hand side of ``(ẋ = −f, ṫ = 1)`` in the rescaled time."""
        s = y[0]
        ts = self.tau(s)
        return [-self.system.f(s) * ts[:, None], ts]

    def fwd(self, y: Sequence[Tensor]) -> list[Tensor]:
        """Right-hand side of ``(ẋ = f, Π̇ = Riccati)`` in the rescaled time; the two starts
        share the path."""
        s, P = y
        ts = self.tau(s)
        rhs = _riccati_rhs(self.system, s[:, None], P, self.Qm, self.Rm)
        return [self.system.f(s) * ts[:, None], rhs * ts[:, None, None, None]]


def _unit_rk4(fun, y: Sequence[Tensor]) -> tuple:
    """One RK4 step of unit length in the rescaled time (the step size is in ``tau``)."""
    return rk4_step(lambda z, _: fun(z), tuple(y), None, 1.0)


def _check_arguments(x: Any, T: float, dt: float, dx: float, tol: float,
                     eq_radius: float) -> None:
    """Refuse non-positive step options and a sample set that is not a finite ``(N, n)``
    tensor."""
    if not (T > 0 and dt > 0 and dx > 0 and tol > 0 and eq_radius > 0):
        raise ConfigError("riccati_targets needs T, dt, dx, tol, eq_radius > 0")
    if not isinstance(x, Tensor) or x.ndim != 2:
        raise DataError("x must be a (N, nx) tensor (or (N, nx + nu) joint points (x, u))")
    if not torch.all(torch.isfinite(x)):
        raise DataError("x contains NaN or inf")


def _setup(system_torch, x: Tensor, Q: Any, R: Any, domain, equilibria: Sequence, pi0: Any,
           dt: float, dx: float) -> tuple[_Flow, list, Tensor]:
    """The flow, the equilibria ``(x_e, S_e)`` and the inflow start ``pi0`` as tensors of
    ``x``'s dtype and device."""
    lower, upper = _as_domain(domain, x.shape[1])
    nx = system_torch.A(x[:1]).shape[-1]  # size of Π (x may be a joint point (x, u))
    lo = torch.as_tensor(lower, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(upper, dtype=x.dtype, device=x.device)
    Qm = _as_matrix(Q, nx, x, "Q")
    eqs = [(torch.as_tensor(np.asarray(e), dtype=x.dtype, device=x.device),
            torch.as_tensor(np.asarray(S), dtype=x.dtype, device=x.device))
           for e, S in equilibria]
    if pi0 is None:
        pi0 = eqs[0][1] if eqs else torch.eye(nx, dtype=x.dtype, device=x.device)
    pi0 = _as_matrix(pi0, nx, x, "pi0")
    Rm = _as_matrix(R, system_torch.C(x[:1]).shape[-2], x, "R")
    flow = _Flow(system=system_torch, lo=lo, hi=hi, half=0.5 * (hi - lo), nx=nx, dt=dt, dx=dx,
                 Qm=Qm, Rm=Rm)
    return flow, eqs, pi0


def _backward(flow: _Flow, x: Tensor, T: float) -> tuple[Tensor, Tensor, Tensor]:
    """Integrate ``ẋ = −f`` from every sample for up to ``T`` seconds, freezing a trajectory
    where its next step would leave the domain; the end points, their backward times and
    step counts."""
    s, t = x.clone(), torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
    steps = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    active = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
    for _ in range(int(math.ceil(T / flow.dt))):
        s_new, t_new = _unit_rk4(flow.back, [s, t])
        upd = active & flow.inside(s_new) & torch.all(torch.isfinite(s_new), -1)
        s = torch.where(upd[:, None], s_new, s)
        t = torch.where(upd, t_new, t)
        steps += upd.long()
        active = upd & (t < T)
        if not bool(active.any()):
            break
    return s, t, steps


def _starts(flow: _Flow, s: Tensor, pi0: Tensor, eqs: list,
            eq_radius: float) -> tuple[Tensor, Tensor]:
    """The two starts ``(pi0/2, 2·pi0)`` of every end point, both replaced by ``S_e`` at an
    end point within ``eq_radius`` of an equilibrium; ``(N, 2, nx, nx)`` and the
    equilibrium mask."""
    nx = flow.nx
    P = torch.stack([0.5 * pi0, 2.0 * pi0]).expand(s.shape[0], 2, nx, nx).clone()
    from_eq = torch.zeros(s.shape[0], dtype=torch.bool, device=s.device)
    for xe, Se in eqs:
        near = torch.linalg.vector_norm((s - xe) / flow.half, dim=-1) <= eq_radius
        P = torch.where(near[:, None, None, None], Se, P)
        from_eq |= near
    return P, from_eq


def _forward(flow: _Flow, s: Tensor, P: Tensor, steps: Tensor) -> tuple[Tensor, Tensor]:
    """Integrate ``(x, Π)`` forward from the end points, each for as many steps as it went
    back (the longest start first, the others joining as their count comes up)."""
    n_max = int(steps.max()) if steps.numel() else 0
    for k in range(n_max):
        go = steps >= n_max - k
        s_new, P_new = _unit_rk4(flow.fwd, [s, P])
        s = torch.where(go[:, None], s_new, s)
        P = torch.where(go[:, None, None, None], P_new, P)
    return s, P


def _agreement(flow: _Flow, s: Tensor, P: Tensor, from_eq: Tensor,
               tol: float) -> tuple[Tensor, Tensor, Tensor]:
    """The mean of the two (symmetrised) runs, their relative gap, and the validity mask: a
    finite value inside the domain with an exact start or a forgotten one."""
    P = 0.5 * (P + P.transpose(-1, -2))
    spread = (torch.linalg.matrix_norm(P[:, 1] - P[:, 0])
              / torch.linalg.matrix_norm(P[:, 1]).clamp_min(1e-300))
    P = 0.5 * (P[:, 0] + P[:, 1])
    ok = torch.all(torch.isfinite(P.reshape(P.shape[0], -1)), -1) & flow.inside(s)
    valid = ok & (from_eq | (spread <= tol))
    return P, spread, valid
