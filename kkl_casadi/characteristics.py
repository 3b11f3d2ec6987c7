"""Exact inverse information matrix along characteristics (independent stage-1 oracle).

The inverse PDRE (eq:P_residual with ϱ = 0) is a first-order hyperbolic PDE for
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

import logging
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import scipy.integrate
import scipy.linalg

from .weights import check_weights  # noqa: F401 (re-exported)
from .errors import DataError, KKLError

log = logging.getLogger(__name__)

__all__ = [
    "check_weights",
    "is_detectable",
    "filter_are",
    "are_residual_floor",
    "EquilibriumInfo",
    "equilibrium_info",
    "detectable_equilibria",
    "info_inv_along_characteristic",
    "exact_info_inv",
    "compare_to_characteristics",
]


# --------------------------------------------------------------------------------------------
# weights, detectability, ARE
# --------------------------------------------------------------------------------------------
def is_detectable(A0: np.ndarray, C0: np.ndarray, tol: float = 1e-9) -> tuple[bool, str]:
    """PBH test: ``(A0, C0)`` is detectable iff ``rank [λI − A0; C0] = n`` for Re λ ≥ 0.

    Returns
    -------
    detectable : bool
    reason : str
        Empty when detectable, otherwise names the undetectable eigenvalue(s).
    """
    A0 = np.atleast_2d(np.asarray(A0, float))
    C0 = np.atleast_2d(np.asarray(C0, float))
    n = A0.shape[0]
    bad = []
    scale = max(1.0, np.linalg.norm(A0), np.linalg.norm(C0))
    for lam in np.linalg.eigvals(A0):
        if lam.real < -tol * scale:
            continue
        M = np.vstack([lam * np.eye(n) - A0, C0.astype(complex)])
        sv = np.linalg.svd(M, compute_uv=False)
        if sv[-1] <= 1e-8 * scale:
            bad.append(lam)
    if bad:
        lams = ", ".join(f"{complex(b).real:.3g}{complex(b).imag:+.3g}j" for b in bad)
        return False, (f"mode(s) with eigenvalue {lams} (Re >= 0) are unobservable from y "
                       "(PBH rank test)")
    return True, ""


def filter_are(A0: np.ndarray, C0: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilizing solution S of the filter ARE ``A0 S + S A0ᵀ + Q − S C0ᵀR⁻¹C0 S = 0``.

    This is eq:PDRE at an equilibrium (``L_f P = 0``) written for ``S = P⁻¹`` (App. A).
    Solved with :func:`scipy.linalg.solve_continuous_are` on ``(A0ᵀ, C0ᵀ, Q, R)``.

    Raises
    ------
    KKLError
        No stabilizing solution (e.g. ``(A0, C0)`` not detectable).
    """
    A0 = np.atleast_2d(np.asarray(A0, float))
    C0 = np.atleast_2d(np.asarray(C0, float))
    try:
        S = scipy.linalg.solve_continuous_are(A0.T, C0.T, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise KKLError(f"the filter ARE has no stabilizing solution: {exc}") from exc
    return 0.5 * (S + S.T)


def _linear_check_S(system, x_eq, Q, R):
    """S from ``linear_check.linearize_and_check`` when that module is available, else None."""
    try:
        from linear_check import linearize_and_check  # type: ignore
    except Exception:  # not written yet / not importable
        return None
    try:
        res = linearize_and_check(system, x_eq, Q, R)
    except Exception as exc:  # the oracle refused (e.g. not detectable): fall back to scipy
        log.debug("linear_check.linearize_and_check failed at %s: %s", x_eq, exc)
        return None
    S = res.get("S") if isinstance(res, dict) else getattr(res, "S", None)
    return None if S is None else np.asarray(S, float)


def are_residual_floor(A0: np.ndarray, C0: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                       n_starts: int = 12, seed: int = 0) -> float:
    r"""Smallest relative ARE residual any symmetric Π can reach at an equilibrium.

    .. math::  \min_{Π = Π^T} \|A_0 Π + Π A_0^T + Q − Π C_0^T R^{-1} C_0 Π\|_F^2 / \|Q\|_F^2 .

    At an equilibrium ``L_f Π = 0``, so this is a lower bound of ‖ϱ(x_eq)‖²/‖Q‖² for *every*
    P̂⁻¹ (eq:P_residual): 0 where the ARE has a solution, positive where the linearization is
    not detectable and Q excites the undetectable mode (reverse Duffing at 0: exactly 1/2 for
    every R, ``Π₁₁ = 0`` — derivation in tests/test_characteristics.py).  Since ϱ is continuous,
    the mean residual over the domain then has a floor set by a neighbourhood of ``x_eq``.
    Computed by ``scipy.optimize.least_squares`` (Levenberg–Marquardt) on the entries of Π from
    ``n_starts`` starting points (0, multiples of I, random), the smallest value kept.
    """
    import scipy.optimize
    A0, C0, Q, R = (np.atleast_2d(np.asarray(M, float)) for M in (A0, C0, Q, R))
    n = A0.shape[0]
    iu = np.triu_indices(n)
    w = np.where(iu[0] == iu[1], 1.0, np.sqrt(2.0))  # Frobenius norm from the upper triangle
    G = C0.T @ np.linalg.solve(R, C0)
    qn = float(np.sum(Q * Q))
    if qn == 0:
        return 0.0

    def res(p):
        Pi = np.zeros((n, n))
        Pi[iu] = p
        Pi = Pi + np.triu(Pi, 1).T
        E = A0 @ Pi + Pi @ A0.T + Q - Pi @ G @ Pi
        return w * E[iu] / np.sqrt(qn)

    rng = np.random.default_rng(seed)
    starts = [np.zeros(len(iu[0]))] + [(10.0 ** k * np.eye(n))[iu] for k in (-1, 0, 1, 2)]
    while len(starts) < n_starts:
        M = rng.standard_normal((n, n))
        starts.append((M @ M.T)[iu] * 10.0 ** rng.uniform(-1, 2))
    best = np.inf
    for p0 in starts:
        sol = scipy.optimize.least_squares(res, p0, method="lm", xtol=1e-15, ftol=1e-15,
                                           gtol=1e-15, max_nfev=20000)
        best = min(best, float(np.sum(sol.fun ** 2)))
    return best


@dataclass
class EquilibriumInfo:
    """What the linearization at an equilibrium says about Π = P⁻¹ there."""

    x: np.ndarray
    A: np.ndarray
    C: np.ndarray
    detectable: bool
    S: np.ndarray | None
    note: str = ""
    extra: dict = field(default_factory=dict)


def equilibrium_info(system, x_eq: Sequence[float], Q: Any, R: Any) -> EquilibriumInfo:
    """Linearize ``system`` at ``x_eq``, test detectability and solve the filter ARE.

    Parameters
    ----------
    system : SymbolicSystem
        Needs ``nx``, ``ny``, ``f`` and ``linearize`` (or ``A``/``C`` casadi Functions).
    x_eq : array_like (nx,)
        An equilibrium (``|f(x_eq)|`` must be ~0).
    Q, R : weights (see :func:`check_weights`).

    Returns
    -------
    EquilibriumInfo
        ``S`` is the stabilizing ARE solution (``linear_check``'s when available, scipy's
        otherwise) or ``None`` with a ``note`` saying why (not detectable, no stabilizing
        solution, S singular).
    """
    Q, R = check_weights(Q, R, system.nx, system.ny)
    x_eq = np.asarray(x_eq, float).reshape(-1)
    if x_eq.shape != (system.nx,) or not np.all(np.isfinite(x_eq)):
        raise DataError(f"equilibrium must be a finite vector of length {system.nx}, got {x_eq}")
    fx = np.asarray(system.f(x_eq), float).reshape(-1)
    if np.linalg.norm(fx) > 1e-8 * max(1.0, np.linalg.norm(x_eq)):
        raise DataError(f"x_eq={x_eq.tolist()} is not an equilibrium: |f(x_eq)| = "
                        f"{np.linalg.norm(fx):.3g}")
    if hasattr(system, "linearize"):
        A0, C0 = (np.atleast_2d(np.asarray(M, float)) for M in system.linearize(x_eq))
    else:
        A0 = np.atleast_2d(np.asarray(system.A(x_eq), float))
        C0 = np.atleast_2d(np.asarray(system.C(x_eq), float))
    ok, why = is_detectable(A0, C0)
    if not ok:
        floor = are_residual_floor(A0, C0, Q, R)
        return EquilibriumInfo(x_eq, A0, C0, False, None,
                               f"linearization at x_eq={x_eq.tolist()} is not detectable: {why}; "
                               "the filter ARE has no stabilizing solution and the exact P^-1 is "
                               "unbounded near this equilibrium, so no ARE value is fitted there; "
                               f"no P_inv makes the residual there smaller than |rho|^2/|Q|^2 = "
                               f"{floor:.4g}", {"are_residual_floor": floor})
    S = _linear_check_S(system, x_eq, Q, R)
    source = "linear_check"
    if S is None:
        source = "scipy"
        try:
            S = filter_are(A0, C0, Q, R)
        except KKLError as exc:
            return EquilibriumInfo(x_eq, A0, C0, True, None,
                                   f"linearization at x_eq={x_eq.tolist()} is detectable but {exc}")
    lam = np.linalg.eigvalsh(S)
    if lam.min() <= 1e-12 * max(1.0, lam.max()):
        return EquilibriumInfo(x_eq, A0, C0, True, None,
                               f"ARE solution at x_eq={x_eq.tolist()} is singular (eigenvalues "
                               f"{lam.tolist()}); P = S^-1 does not exist there",
                               {"S_singular": S})
    return EquilibriumInfo(x_eq, A0, C0, True, S, "", {"source": source})


def _in_box(x, lower, upper, tol=1e-12):
    return bool(np.all(x >= lower - tol) and np.all(x <= upper + tol))


def detectable_equilibria(system, Q: Any, R: Any,
                          equilibria: Sequence[Sequence[float]] | None = None
                          ) -> list[EquilibriumInfo]:
    """:func:`equilibrium_info` for every equilibrium in the domain.

    ``equilibria`` defaults to ``system.equilibria()``; points outside ``system.domain`` are
    skipped.  The result keeps non-detectable ones too (``S is None``, with a note), sorted by
    distance to the domain centre.
    """
    if equilibria is None:
        equilibria = system.equilibria() if hasattr(system, "equilibria") else []
    lower, upper = (np.asarray(b, float) for b in system.domain)
    centre = 0.5 * (lower + upper)
    infos = []
    for xe in equilibria:
        xe = np.asarray(xe, float).reshape(-1)
        if not _in_box(xe, lower, upper):
            continue
        infos.append(equilibrium_info(system, xe, Q, R))
    infos.sort(key=lambda e: float(np.linalg.norm((e.x - centre) / (upper - lower))))
    return infos


# --------------------------------------------------------------------------------------------
# characteristics
# --------------------------------------------------------------------------------------------
def _numeric(system):
    nx, ny = system.nx, system.ny

    def f(x):
        return np.asarray(system.f(x), float).reshape(nx)

    def A(x):
        return np.asarray(system.A(x), float).reshape(nx, nx)

    def C(x):
        return np.asarray(system.C(x), float).reshape(ny, nx)
    return f, A, C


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
    Q, R = check_weights(Q, R, system.nx, system.ny)
    nx = system.nx
    x = np.asarray(x, float).reshape(-1)
    if x.shape != (nx,) or not np.all(np.isfinite(x)):
        raise DataError(f"x must be a finite vector of length {nx}, got {x}")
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
        torch module ``x (..., nx) -> (..., nx, nx)`` (e.g. :class:`kkl_casadi.info.InfoInvNet`).

    Returns
    -------
    dict
        ``points``, ``rel_err`` (per point ``‖P̂⁻¹ − Π‖_F / ‖Π‖_F``), ``max_rel_err``,
        ``mean_rel_err``, ``exact`` and ``learned`` matrices.
    """
    import torch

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
