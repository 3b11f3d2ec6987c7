"""Riccati targets: ``Π = P⁻¹`` integrated along characteristics (batched torch RK4),
the supervision of stage 1 where an equilibrium or an inflow boundary fixes the solution.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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
        ``(N, nx + nu)`` with :class:`~kkl_casadi.systems.frozen.FrozenInputView` as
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
    if not (T > 0 and dt > 0 and dx > 0 and tol > 0 and eq_radius > 0):
        raise ConfigError("riccati_targets needs T, dt, dx, tol, eq_radius > 0")
    if not isinstance(x, Tensor) or x.ndim != 2:
        raise DataError("x must be a (N, nx) tensor (or (N, nx + nu) joint points (x, u))")
    if not torch.all(torch.isfinite(x)):
        raise DataError("x contains NaN or inf")
    lower, upper = _as_domain(domain, x.shape[1])
    nx = system_torch.A(x[:1]).shape[-1]  # size of Π (x may be a joint point (x, u))
    lo = torch.as_tensor(lower, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(upper, dtype=x.dtype, device=x.device)
    half = 0.5 * (hi - lo)
    Qm = _as_matrix(Q, nx, x, "Q")
    eqs = [(torch.as_tensor(np.asarray(e), dtype=x.dtype, device=x.device),
            torch.as_tensor(np.asarray(S), dtype=x.dtype, device=x.device))
           for e, S in equilibria]
    if pi0 is None:
        pi0 = eqs[0][1] if eqs else torch.eye(nx, dtype=x.dtype, device=x.device)
    pi0 = _as_matrix(pi0, nx, x, "pi0")
    f = system_torch.f
    Rm = _as_matrix(R, system_torch.C(x[:1]).shape[-2], x, "R")

    def tau(s):
        return dt / (1.0 + dt * torch.linalg.vector_norm(f(s) / half, dim=-1) / dx)

    def inside(s):
        return torch.all((s >= lo) & (s <= hi), dim=-1)

    def rk4(fun, y):
        # unit step in the rescaled time (the step size is in tau)
        return rk4_step(lambda z, _: fun(z), tuple(y), None, 1.0)

    def back(y):
        s = y[0]
        ts = tau(s)
        return [-f(s) * ts[:, None], ts]

    def fwd(y):
        s, P = y
        ts = tau(s)
        rhs = _riccati_rhs(system_torch, s[:, None], P, Qm, Rm)  # two starts share the path
        return [f(s) * ts[:, None], rhs * ts[:, None, None, None]]

    K = int(math.ceil(T / dt))
    with torch.no_grad():
        s, t = x.clone(), torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        steps = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        active = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        for _ in range(K):
            s_new, t_new = rk4(back, [s, t])
            upd = active & inside(s_new) & torch.all(torch.isfinite(s_new), -1)
            s = torch.where(upd[:, None], s_new, s)
            t = torch.where(upd, t_new, t)
            steps += upd.long()
            active = upd & (t < T)
            if not bool(active.any()):
                break
        P = torch.stack([0.5 * pi0, 2.0 * pi0]).expand(x.shape[0], 2, nx, nx).clone()
        from_eq = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for xe, Se in eqs:
            near = torch.linalg.vector_norm((s - xe) / half, dim=-1) <= eq_radius
            P = torch.where(near[:, None, None, None], Se, P)
            from_eq |= near
        n_max = int(steps.max()) if steps.numel() else 0
        for k in range(n_max):
            go = steps >= n_max - k
            s_new, P_new = rk4(fwd, [s, P])
            s = torch.where(go[:, None], s_new, s)
            P = torch.where(go[:, None, None, None], P_new, P)
        P = 0.5 * (P + P.transpose(-1, -2))
        spread = (torch.linalg.matrix_norm(P[:, 1] - P[:, 0])
                  / torch.linalg.matrix_norm(P[:, 1]).clamp_min(1e-300))
        P = 0.5 * (P[:, 0] + P[:, 1])
        ok = torch.all(torch.isfinite(P.reshape(P.shape[0], -1)), -1) & inside(s)
        valid = ok & (from_eq | (spread <= tol))
    return {"x": s, "Pi": P, "valid": valid, "spread": spread, "elapsed": t, "from_eq": from_eq}
