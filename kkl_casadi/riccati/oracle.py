"""The inverse PDRE (eq:P_residual with ϱ = 0) is a first-order hyperbolic PDE for
``Π(x) = P(x)⁻¹``:

.. math::  L_f Π(x) = A(x) Π + Π A(x)^T + Q - Π C(x)^T R^{-1} C(x) Π .

Its characteristics are the trajectories of ``ẋ = f(x)``: along any solution ``x(t)``,
``Π(t) = Π(x(t))`` obeys the forward Riccati ODE

.. math::  \\dot Π = A(x(t)) Π + Π A(x(t))^T + Q - Π C(x(t))^T R^{-1} C(x(t)) Π .

At an equilibrium ``x_eq`` (``f = 0``) the PDRE reduces to the filter ARE of the linearization
``(A_0, C_0)``, whose stabilizing solution ``S`` is ``Π(x_eq)`` when ``(A_0, C_0)`` is
detectable.  So for a point ``x`` whose backward trajectory tends to ``x_eq`` (e.g. anywhere
inside the Van der Pol limit cycle), ``Π(x)`` is obtained by integrating ``x`` backward until it
is within ``radius`` of ``x_eq`` and then the Riccati ODE forward from ``S`` along the same path.
The Riccati flow forgets its initial value exponentially, so the answer does not depend on
where the backward integration stops (checked by :func:`info_inv_along_characteristic` with two
radii when ``check_radius`` is set).

Everything here is numpy/scipy/CasADi (``system.f``, ``system.A``, ``system.C`` evaluated
numerically, ``scipy.integrate.solve_ivp`` with tight tolerances): it shares no code with the
torch export or the learned network it checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

import scipy.integrate

from ..errors import DataError, KKLError
from ..weights import check_weights
from .equilibria import EquilibriumInfo, detectable_equilibria


def _numeric(system):
    nx, ny = system.nx, system.ny

    def f(x):
        return np.asarray(system.f(x), float).reshape(nx)

    def A(x):
        return np.asarray(system.A(x), float).reshape(nx, nx)

    def C(x):
        return np.asarray(system.C(x), float).reshape(ny, nx)
    return f, A, C


def _weights_and_point(system, Q, R, x, what: str):
    Q, R = check_weights(Q, R, system.nx, system.ny)
    x = np.asarray(x, float).reshape(-1)
    if x.shape != (system.nx,) or not np.all(np.isfinite(x)):
        raise DataError(f"{what} must be a finite vector of length {system.nx}, got {x}")
    return Q, R, x


def info_inv_along_characteristic(system, x: Sequence[float], Q: Any, R: Any, *,
                                  eq: EquilibriumInfo | None = None, radius: float = 1e-4,
                                  t_max: float = 500.0, rtol: float = 1e-11,
                                  atol: float = 1e-13, escape: float = 4.0,
                                  check_radius: bool = False) -> tuple[np.ndarray, dict]:
    """Exact ``Π(x) = P⁻¹(x)`` by the method of characteristics.

    1. Integrate ``ẋ = −f(x)`` from ``x`` until ``|x − x_eq| = radius·d`` (``d`` the domain
       diagonal), time ``T``.
    2. Integrate ``Π̇ = AΠ + ΠAᵀ + Q − ΠCᵀR⁻¹CΠ`` (eq:P_residual with ϱ = 0, along f) forward
       over ``[0, T]`` from ``Π(0) = S`` (the ARE solution at ``x_eq``), with the state taken
       from the dense output of step 1 (so step 2 never re-integrates the unstable forward
       flow).

    Parameters
    ----------
    system : SymbolicSystem
    x : array_like (nx,)
    Q, R : weights
    eq : EquilibriumInfo, optional
        The equilibrium to run back to; default: the detectable equilibrium of
        :func:`detectable_equilibria` that the backward trajectory reaches.
    radius : float
        Stopping distance, relative to the domain diagonal.
    t_max : float
        Longest backward time.
    rtol, atol : float
        ``solve_ivp`` (DOP853) tolerances.
    escape : float
        The backward trajectory fails if it leaves the domain enlarged ``escape`` times.
    check_radius : bool
        Also compute with ``radius/10`` and report the difference in ``info["radius_delta"]``.

    Returns
    -------
    Pi : ndarray (nx, nx)
    info : dict
        ``T`` (backward time), ``x_eq``, ``x_stop``, and ``radius_delta`` when requested.

    Raises
    ------
    DataError
        Bad ``x``, or the backward trajectory does not reach a detectable equilibrium within
        ``t_max`` (e.g. ``x`` outside the region of repulsion) or escapes the enlarged domain.
    KKLError
        The system has no detectable equilibrium to start from.
    """
    Q, R, x = _weights_and_point(system, Q, R, x, "x")
    nx = system.nx
    f, A, C = _numeric(system)
    lower, upper = (np.asarray(b, float) for b in system.domain)
    diag = float(np.linalg.norm(upper - lower))
    centre, half = 0.5 * (lower + upper), 0.5 * (upper - lower)
    if eq is None:
        cands = [e for e in detectable_equilibria(system, Q, R) if e.S is not None]
        if not cands:
            raise KKLError(f"system {getattr(system, 'name', '?')!r} has no equilibrium with a "
                           "detectable linearization in its domain: the characteristics oracle "
                           "needs one (the exact P^-1 at the start of each characteristic)")
    else:
        if eq.S is None:
            raise KKLError(f"equilibrium {eq.x.tolist()} has no ARE solution: {eq.note}")
        cands = [eq]
    r_stop = radius * diag
    Rinv = np.linalg.inv(R)

    def back_rhs(t, s):
        return -f(s)

    events = []
    for e in cands:
        def ev(t, s, xe=e.x):
            return np.linalg.norm(s - xe) - r_stop
        ev.terminal, ev.direction = True, -1
        events.append(ev)

    def ev_escape(t, s):
        return escape - np.max(np.abs((s - centre) / half))
    ev_escape.terminal, ev_escape.direction = True, -1
    events.append(ev_escape)

    hit = [i for i, e in enumerate(cands) if np.linalg.norm(x - e.x) <= r_stop]
    if hit:
        e = cands[hit[0]]
        # already next to the equilibrium: integrate a zero-length characteristic
        return e.S.copy(), {"T": 0.0, "x_eq": e.x, "x_stop": x}
    back = scipy.integrate.solve_ivp(back_rhs, (0.0, t_max), x, method="DOP853", rtol=rtol,
                                     atol=atol, events=events, dense_output=True)
    which = [i for i, te in enumerate(back.t_events[:-1]) if len(te)]
    if back.status != 1 or not which:
        why = ("left the domain (enlarged x%g)" % escape if len(back.t_events[-1])
               else f"did not reach an equilibrium within t_max={t_max}")
        raise DataError(f"the backward trajectory from x={x.tolist()} {why}: P^-1 there is not "
                        "determined by a detectable equilibrium (outside its region of "
                        "repulsion)")
    e = cands[which[0]]
    T = float(back.t_events[which[0]][0])
    path = back.sol

    def pi_rhs(s, p):
        xs = path(T - s)
        Pi = p.reshape(nx, nx)
        Ax, Cx = A(xs), C(xs)
        dPi = Ax @ Pi + Pi @ Ax.T + Q - Pi @ Cx.T @ Rinv @ Cx @ Pi
        return dPi.reshape(-1)

    fwd = scipy.integrate.solve_ivp(pi_rhs, (0.0, T), e.S.reshape(-1), method="DOP853",
                                    rtol=rtol, atol=atol * max(1.0, np.abs(e.S).max()))
    if fwd.status != 0:
        raise KKLError(f"Riccati integration along the characteristic of {x.tolist()} failed: "
                       f"{fwd.message}")
    Pi = fwd.y[:, -1].reshape(nx, nx)
    Pi = 0.5 * (Pi + Pi.T)
    info = {"T": T, "x_eq": e.x, "x_stop": path(T)}
    if check_radius:
        Pi2, _ = info_inv_along_characteristic(system, x, Q, R, eq=e, radius=radius / 10,
                                               t_max=t_max, rtol=rtol, atol=atol, escape=escape)
        info["radius_delta"] = float(np.linalg.norm(Pi2 - Pi) / np.linalg.norm(Pi2))
    return Pi, info


def exact_info_inv(system, points: Any, Q: Any, R: Any, **kwargs) -> np.ndarray:
    """:func:`info_inv_along_characteristic` for each row of ``points`` ``(M, nx)``.

    Returns ``(M, nx, nx)`` float64.
    """
    pts = np.atleast_2d(np.asarray(points, float))
    if pts.ndim != 2 or pts.shape[1] != system.nx:
        raise DataError(f"points must have shape (M, {system.nx}), got {pts.shape}")
    Q, R = check_weights(Q, R, system.nx, system.ny)
    eqs = kwargs.pop("eq", None)
    if eqs is None:
        cands = [e for e in detectable_equilibria(system, Q, R) if e.S is not None]
        eqs = cands[0] if len(cands) == 1 else None
    return np.stack([info_inv_along_characteristic(system, p, Q, R, eq=eqs, **kwargs)[0]
                     for p in pts])


def compare_to_characteristics(model, system, points: Any, Q: Any, R: Any,
                               **kwargs) -> dict:
    """Relative Frobenius error of a learned ``P̂⁻¹`` against :func:`exact_info_inv`.

    Parameters
    ----------
    model : callable
        torch module ``x (..., nx) -> (..., nx, nx)`` (e.g. :class:`kkl_casadi.riccati.InfoInvNet`).

    Returns
    -------
    dict
        ``points``, ``rel_err`` (per point ``‖P̂⁻¹ − Π‖_F / ‖Π‖_F``), ``max_rel_err``,
        ``mean_rel_err``, ``exact`` and ``learned`` matrices.
    """

    pts = np.atleast_2d(np.asarray(points, float))
    exact = exact_info_inv(system, pts, Q, R, **kwargs)
    p0 = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    dtype = p0.dtype if p0 is not None else torch.float64
    with torch.no_grad():
        learned = model(torch.as_tensor(pts, dtype=dtype)).double().cpu().numpy()
    rel = np.linalg.norm(learned - exact, axis=(1, 2)) / np.linalg.norm(exact, axis=(1, 2))
    return {"points": pts.tolist(), "rel_err": rel.tolist(), "max_rel_err": float(rel.max()),
            "mean_rel_err": float(rel.mean()), "exact": exact.tolist(),
            "learned": learned.tolist()}


def info_inv_by_forgetting(system, x0: Sequence[float], Q: Any, R: Any, *,
                           T: float = 20.0, scales: tuple[float, float] = (0.1, 10.0),
                           rtol: float = 1e-10, atol: float = 1e-12) -> tuple:
    """``Π = P⁻¹`` at the end of a forward trajectory, from the Riccati flow's forgetting.

    Where no detectable equilibrium starts the characteristics (a chaotic attractor: Lorenz,
    Rössler), integrate ``(x, Π)`` forward from ``x0`` over ``[0, T]``,

    .. math::  \\dot x = f(x), \\qquad
               \\dot Π = A(x)Π + ΠA(x)^T + Q − ΠC(x)^TR^{-1}C(x)Π ,

    from two starts ``Π(0) = s I`` with ``s`` = ``scales`` (one below, one above the solution,
    so the two flows bracket it: the Riccati flow is monotone in its initial value).  Along a
    trajectory on which the system is uniformly detectable the flow forgets its start
    exponentially and both runs tend to the one bounded solution, ``Π(x(T)) = P⁻¹(x(T))`` of
    eq:P_residual; their relative gap is returned as the error bar.  scipy DOP853 on the CasADi
    functions: it shares no code with the torch network it checks.

    Returns
    -------
    x_end : ndarray (nx,)
    Pi : ndarray (nx, nx), the mean of the two runs
    spread : float, ``‖Π_a − Π_b‖_F / ‖Π‖_F``
    """
    Q, R, x0 = _weights_and_point(system, Q, R, x0, "x0")
    nx = system.nx
    f, A, C = _numeric(system)
    Rinv = np.linalg.inv(R)

    m = len(scales)

    def rhs(t, s):
        # one state trajectory drives every flow: integrated apart, the copies of a chaotic
        # x(t) would separate (rounding grows at the largest Lyapunov exponent) and the gap
        # would measure that instead of the flow's forgetting
        x, Pis = s[:nx], s[nx:].reshape(m, nx, nx)
        Ax, Cx = A(x), C(x)
        G = Cx.T @ Rinv @ Cx
        dPi = Ax @ Pis + Pis @ Ax.T + Q - Pis @ G @ Pis
        return np.concatenate([f(x), dPi.reshape(-1)])

    s0 = np.concatenate([x0] + [(s * np.eye(nx)).reshape(-1) for s in scales])
    sol = scipy.integrate.solve_ivp(rhs, (0.0, float(T)), s0, method="DOP853", rtol=rtol,
                                    atol=atol)
    if sol.status != 0 or not np.all(np.isfinite(sol.y[:, -1])):
        raise KKLError(f"Riccati integration from {x0.tolist()} failed: {sol.message}")
    end = sol.y[:, -1]
    x_end = end[:nx]
    Pa, Pb = (0.5 * (P + P.T) for P in end[nx:].reshape(m, nx, nx)[[0, -1]])
    Pi = 0.5 * (Pa + Pb)
    return x_end, Pi, float(np.linalg.norm(Pa - Pb) / np.linalg.norm(Pi))


def compare_by_forgetting(model, system, x0: Any, Q: Any, R: Any, *, T: float = 20.0,
                          transient: float = 0.0, tol: float = 1e-6, **kwargs) -> dict:
    """Relative Frobenius error of a learned ``P̂⁻¹`` against :func:`info_inv_by_forgetting`.

    Each row of ``x0`` is first run for ``transient`` seconds (onto the attractor), then the
    two Riccati flows for ``T`` seconds; points whose two flows differ by more than ``tol``, or
    that end outside the domain, are not scored (``n_scored`` says how many were).

    Returns
    -------
    dict with ``n``, ``n_scored``, ``rel_err`` (scored points), ``median_rel_err``,
    ``max_rel_err``, ``max_spread``.
    """
    pts = np.atleast_2d(np.asarray(x0, float))
    f, _, _ = _numeric(system)
    lower, upper = (np.asarray(b, float) for b in system.domain)
    ends, exact, spreads = [], [], []
    for p in pts:
        if transient > 0:
            p = scipy.integrate.solve_ivp(lambda t, s: f(s), (0.0, float(transient)), p,
                                          method="DOP853", rtol=1e-10, atol=1e-12).y[:, -1]
        xe, Pi, sp = info_inv_by_forgetting(system, p, Q, R, T=T, **kwargs)
        if sp <= tol and np.all(xe >= lower) and np.all(xe <= upper):
            ends.append(xe)
            exact.append(Pi)
        spreads.append(sp)
    out = {"n": int(len(pts)), "n_scored": len(ends), "max_spread": float(max(spreads))}
    if not ends:
        return dict(out, rel_err=[], median_rel_err=None, max_rel_err=None)
    p0 = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    dtype = p0.dtype if p0 is not None else torch.float64
    with torch.no_grad():
        learned = model(torch.as_tensor(np.stack(ends), dtype=dtype)).double().cpu().numpy()
    exact = np.stack(exact)
    rel = np.linalg.norm(learned - exact, axis=(1, 2)) / np.linalg.norm(exact, axis=(1, 2))
    return dict(out, rel_err=rel.tolist(), median_rel_err=float(np.median(rel)),
                max_rel_err=float(rel.max()))
