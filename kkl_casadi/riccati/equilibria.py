"""Equilibria of the plant for stage 1: detectability, the filter ARE, the residual floor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


from ..errors import DataError
from ..systems.symbolic import is_detectable
from ..weights import check_weights


def are_residual_floor(A0: np.ndarray, C0: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                       n_starts: int = 12, seed: int = 0) -> float:
    r"""Smallest relative ARE residual any symmetric Π can reach at an equilibrium.

    .. math::  \min_{Π = Π^T} \|A_0 Π + Π A_0^T + Q − Π C_0^T R^{-1} C_0 Π\|_F^2 / \|Q\|_F^2 .

    At an equilibrium ``L_f Π = 0``, so this is a lower bound of ‖ϱ(x_eq)‖²/‖Q‖² for *every*
    P̂⁻¹ (eq:P_residual): 0 where the ARE has a solution, positive where the linearization is
    not detectable and Q excites the undetectable mode (reverse Duffing at 0: exactly 1/2 for
    every R, ``Π₁₁ = 0`` — derivation in tests/test_riccati_oracle.py).  Since ϱ is continuous,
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
        ``S`` is the stabilizing ARE solution (:func:`linear_check.solve_filter_are`, the one
        ARE path of the project) or ``None`` with a ``note`` saying why (not detectable, or
        linear_check refused the ARE, e.g. S singular).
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
                               f"no P̂⁻¹ makes the residual there smaller than |rho|^2/|Q|^2 = "
                               f"{floor:.4g}", {"are_residual_floor": floor})
    from linear_check import LinearCheckError, solve_filter_are

    try:
        S = solve_filter_are(A0, C0, Q, R).S
    except LinearCheckError as exc:
        # detectable, yet linear_check refuses the ARE (e.g. S singular: a stable mode without
        # process noise): no ARE value is fitted here, and the note says why
        return EquilibriumInfo(x_eq, A0, C0, True, None,
                               f"linearization at x_eq={x_eq.tolist()} is detectable but "
                               f"linear_check refused its filter ARE: {exc}",
                               {"refusal": type(exc).__name__})
    return EquilibriumInfo(x_eq, A0, C0, True, S, "", {"source": "linear_check"})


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
