r"""The linear check: every closed-form identity of the paper's Appendix A, verified.

:func:`check` solves the filter ARE of ``(A, C, Q, R)``, forms the information matrix and the
optimal gain, builds (or takes) a linear KKL observer ``z' = F z + G y, xhat = tau z`` and
reports each identity as ``{value, tol, passed}``:

==============================  ==========================================================
check                           quantity (relative unless stated)
==============================  ==========================================================
``filter_are_residual``         :math:`AS + SA^\top + Q - SC^\top R^{-1}CS`
``info_are_residual``           :math:`PA + A^\top P + PQP - C^\top R^{-1}C` (eq:PDRE, L_fP=0)
``S_control_vs_scipy``          python-control ``lqe`` vs ``scipy solve_continuous_are``
``S_control_vs_hamiltonian``    vs the ordered-Schur Hamiltonian solution
``K_control_vs_scipy``          the two optimal gains
``K_equals_Pinv_Ct_Rinv``       :math:`K_{opt} = P^{-1}C^\top R^{-1}` with :math:`P = S^{-1}`
``closed_loop_hurwitz``         spectral abscissa of :math:`A - K_{opt}C` (must be < 0)
``lyapunov_identity``           :math:`(A-KC)^\top P + P(A-KC) + PQP + C^\top R^{-1}C`
``sylvester_residual``          :math:`TA - FT - GC`
``T_recovered``                 T from ``control.lyap(F, -A, G C)`` vs the T used
``T_control_vs_scipy``          the same from ``scipy.linalg.solve_sylvester``
``left_inverse``                :math:`\|\tau T - I\|` (absolute)
``psi_equals_K_opt``            :math:`\Psi = \tau G` vs :math:`K_{opt}` (local optimality)
``F_T_equals_T_A_KC``           :math:`FT - T(A - K_{opt}C)` (proves the spectral inclusion)
``spectrum_F_contains_A_KC``    :math:`\sigma(A - K_{opt}C) \subseteq \sigma(F)` (equal if nz=nx)
``F_hurwitz``                   spectral abscissa of F (must be < 0)
``covariance_equals_S``         :math:`\tau\Sigma_e\tau^\top` vs S
``kalman_optimality``           :math:`\lambda_{min}(\tau\Sigma_e\tau^\top - S)/\|S\|\ge -tol`
==============================  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from scipy.optimize import linear_sum_assignment

from . import _validate as V
from .covariance import kkl_error_covariance, observer_error_covariance
from .errors import (LinearCheckError, NotEquilibriumError, ShapeError,
                     SylvesterNotUniqueError)
from .latent import (left_inverse, lifted_observer, transversal_injection, transversal_leak)
from .riccati import (PBH_RTOL, filter_are_residual, info_are_residual,
                      lyapunov_identity_residual, solve_filter_are, solve_filter_are_hamiltonian,
                      solve_filter_are_scipy)
from .sylvester import (check_conditioning, controllable_injection, format_eigenvalues,
                        intertwiner, random_well_conditioned, shared_eigenvalues,
                        solve_kkl_sylvester, spectral_separation, sylvester_residual)

#: default relative tolerance of residual checks (scaled by condition numbers, see `check`).
RTOL = 1e-9

#: names of the checks of :func:`check`, in report order (``kalman_optimality`` is left out
#: when F is not Hurwitz).
CHECK_NAMES = (
    "filter_are_residual", "info_are_residual", "S_control_vs_scipy",
    "S_control_vs_hamiltonian", "K_control_vs_scipy", "K_equals_Pinv_Ct_Rinv",
    "closed_loop_hurwitz", "lyapunov_identity", "sylvester_residual", "T_recovered",
    "T_control_vs_scipy", "left_inverse", "psi_equals_K_opt", "F_T_equals_T_A_KC",
    "spectrum_F_contains_A_KC", "F_hurwitz", "covariance_equals_S", "kalman_optimality",
)


@dataclass
class Check:
    """One verified identity: ``passed = value <= tol`` (or ``value < tol`` for strict)."""

    value: float
    tol: float
    passed: bool

    def to_dict(self) -> dict:
        return {"value": float(self.value), "tol": float(self.tol), "passed": bool(self.passed)}


def _le(value: float, tol: float) -> Check:
    return Check(float(value), float(tol), bool(np.isfinite(value) and value <= tol))


def _lt(value: float, tol: float) -> Check:
    return Check(float(value), float(tol), bool(np.isfinite(value) and value < tol))


def _rel_diff(X: np.ndarray, Y: np.ndarray) -> float:
    return V.rel(np.linalg.norm(X - Y), max(np.linalg.norm(X), np.linalg.norm(Y)))


def sylvester_operator_separation(F: np.ndarray, A: np.ndarray, max_size: int = 1600) -> float:
    r"""Relative separation :math:`\sigma_{min}(L)/\|L\|_2` of the Sylvester operator
    :math:`L(T) = FT - TA`, i.e. :math:`L = I\otimes F - A^\top\otimes I` on ``vec(T)``: the
    inverse condition number of the Sylvester equation (1/cond bounds the relative error of T
    per unit relative residual). Above ``max_size`` unknowns the eigenvalue separation is
    used instead (cheaper, optimistic for non-normal matrices)."""
    nz, nx = F.shape[0], A.shape[0]
    if nz * nx > max_size:
        return max(spectral_separation(F, A), 1e-300)
    L = np.kron(np.eye(nx), F) - np.kron(A.T, np.eye(nz))
    s = np.linalg.svd(L, compute_uv=False)
    return max(float(s[-1] / s[0]), 1e-300)


def eigenvalue_condition(M: np.ndarray) -> float:
    """Largest eigenvalue condition number ``1 / |y_i^H x_i|`` (unit left / right eigenvectors);
    ``inf`` for a defective matrix."""
    _, vl, vr = sla.eig(M, left=True, right=True)
    d = np.abs(np.sum(vl.conj() * vr, axis=0))
    return float(np.max(1.0 / np.maximum(d, 1e-300)))


def spectrum_inclusion_error(sub: np.ndarray, full: np.ndarray) -> float:
    """Max distance of an optimal one-to-one matching of eigenvalues of ``sub`` into those of
    ``full`` (Hungarian assignment), divided by ``max(1, max |eig|)``."""
    a, b = np.linalg.eigvals(sub), np.linalg.eigvals(full)
    D = np.abs(a[:, None] - b[None, :])
    r, c = linear_sum_assignment(D)
    return float(D[r, c].max()) / max(1.0, float(np.max(np.abs(b))))


@dataclass
class LinearCheckResult:
    """Result of :func:`check`. ``K`` is ``K_opt``; ``Sigma`` is the observer's error
    covariance :math:`\\tau\\Sigma_e\\tau^\\top`; ``mode`` is ``'matched'`` (constructed with
    :math:`\\Psi = K_{opt}`) or ``'heuristic'`` (user / default (F, G), Psi from Sylvester)."""

    A: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    P: np.ndarray
    K: np.ndarray
    poles: np.ndarray
    T: np.ndarray
    tau: np.ndarray
    F: np.ndarray
    G: np.ndarray
    Psi: np.ndarray
    Sigma: np.ndarray
    mode: str
    checks: dict[str, Check]
    diagnostics: dict[str, Any] = field(default_factory=dict)

    @property
    def K_opt(self) -> np.ndarray:
        return self.K

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks.values())

    @property
    def failed(self) -> list[str]:
        return [k for k, c in self.checks.items() if not c.passed]

    def to_dict(self) -> dict:
        """JSON-able dict: the keys of the ``--json`` contract (S, P, K, T, F, G, checks as
        ``{name: {value, tol, passed}}``, passed) and extras (tau, Psi, Sigma, poles as
        [re, im] pairs, mode, diagnostics)."""
        def m(X):
            return np.asarray(X, dtype=float).tolist()
        return {
            "S": m(self.S), "P": m(self.P), "K": m(self.K), "T": m(self.T), "F": m(self.F),
            "G": m(self.G),
            "checks": {k: c.to_dict() for k, c in self.checks.items()},
            "passed": self.passed,
            "tau": m(self.tau), "Psi": m(self.Psi), "Sigma": m(self.Sigma),
            "poles": [[float(p.real), float(p.imag)] for p in self.poles],
            "mode": self.mode,
            "diagnostics": {k: (float(v) if isinstance(v, (float, np.floating)) else v)
                            for k, v in self.diagnostics.items()},
        }

    def report(self) -> str:
        """Human-readable multi-line report."""
        nx, nz = self.A.shape[0], self.F.shape[0]
        np_opts = dict(precision=6, suppress_small=True, max_line_width=100)
        lines = [f"linear check: nx = {nx}, ny = {self.C.shape[0]}, nz = {nz}, "
                 f"observer = {self.mode}", ""]
        for name, X in [("S (filter covariance)", self.S), ("P = S^-1 (information)", self.P),
                        ("K_opt = P^-1 C^T R^-1", self.K), ("T", self.T), ("F", self.F),
                        ("G", self.G)]:
            lines.append(f"{name}:")
            lines.append("  " + np.array2string(np.asarray(X), **np_opts).replace("\n", "\n  "))
        lines.append("poles of A - K_opt C: " + ", ".join(
            f"{p.real:.6g}{p.imag:+.6g}j" for p in self.poles))
        lines.append("")
        w = max(len(k) for k in self.checks)
        for k, c in self.checks.items():
            lines.append(f"  [{'PASS' if c.passed else 'FAIL'}] {k:<{w}}  "
                         f"value = {c.value:.3e}   tol = {c.tol:.1e}")
        if self.diagnostics:
            lines.append("")
            lines.append("diagnostics:")
            for k, v in self.diagnostics.items():
                lines.append(f"  {k} = {v:.6g}" if isinstance(v, (float, int, np.floating))
                             else f"  {k} = {v}")
        lines.append("")
        lines.append("ALL CHECKS PASSED" if self.passed
                     else f"FAILED: {', '.join(self.failed)}")
        return "\n".join(lines)


def _singular_T_advice(A: np.ndarray, C: np.ndarray) -> str:
    """What to change when the T solved from a user's (F, G) is (nearly) singular."""
    unseen = [v for v in np.linalg.eigvals(A) if _unobservable(A, C, v)]
    if unseen:
        return (f"A has the mode(s) {format_eigenvalues(unseen)} that y does not see, so every "
                'T solving TA = FT + GC is singular; measure that mode (a row of "C" that sees '
                'it) or leave it out of "A", "C", "Q"')
    return ('choose another "G" (or "F"): a nearly uncontrollable (F, G) or eigenvalues of F '
            "close to those of A make T nearly singular")


def _unobservable(A: np.ndarray, C: np.ndarray, lam: complex) -> bool:
    """PBH test: ``[A - lam I; C]`` loses rank, i.e. the mode ``lam`` of A is unseen by y."""
    n = A.shape[0]
    scale = max(1.0, np.linalg.norm(A, 2), np.linalg.norm(C, 2))
    smin = np.linalg.svd(np.vstack([A - lam * np.eye(n), C]), compute_uv=False)[-1]
    return bool(smin <= PBH_RTOL * scale)


def require_unique_sylvester(F: np.ndarray, A: np.ndarray, C: np.ndarray, *,
                             built: bool) -> None:
    r"""Raise unless :math:`\sigma(F)\cap\sigma(A) = \emptyset`, with advice that fits who
    chose F.

    Parameters
    ----------
    F, A, C : ndarray
        Latent dynamics and plant.
    built : bool
        ``True`` when :func:`check` built F itself (the matched observer, whose spectrum is
        :math:`\sigma(A - K_{opt}C)` plus transversal poles already chosen away from
        :math:`\sigma(A)`): the message then names the JSON keys that change the outcome.
        ``False`` when the user gave F.

    Raises
    ------
    SylvesterNotUniqueError
        The spectra intersect (same criterion as :func:`solve_kkl_sylvester`).
    """
    shared = shared_eigenvalues(F, A)
    if not shared.size:
        return
    lam = format_eigenvalues(shared)
    spec_a = format_eigenvalues(np.linalg.eigvals(A))
    if not built:
        raise SylvesterNotUniqueError(
            f'sigma(F) and sigma(A) intersect at {lam}: the Sylvester equation TA = FT + GC '
            f'has no unique T for the given "F"; change "F" so that its eigenvalues avoid '
            f"sigma(A) = {{{spec_a}}}")
    unseen = [v for v in shared if _unobservable(A, C, v)]
    if unseen:
        raise SylvesterNotUniqueError(
            f"sigma(A - K_opt C) and sigma(A) intersect at {lam}: A has the stable mode(s) "
            f"{format_eigenvalues(unseen)} that y does not see, which no gain moves, so the "
            "Sylvester equation TA = FT + GC of the optimal observer has no unique T (and any "
            "F avoiding them gives a T that is not injective); measure that mode (a row of "
            '"C" that sees it) or leave it out of "A", "C", "Q" (keep the observable part)')
    raise SylvesterNotUniqueError(
        f"sigma(A - K_opt C) and sigma(A) intersect at {lam}: the weights place an optimal "
        "closed-loop pole on an eigenvalue of A, so the Sylvester equation TA = FT + GC of the "
        'optimal observer has no unique T; change the shape of "Q" or "R" (not only their '
        'scale), or check a heuristic observer instead by giving "F" (eigenvalues away from '
        f'sigma(A) = {{{spec_a}}}) and "G"')


@dataclass(frozen=True)
class _Filter:
    """The filter ARE of ``(A, C, Q, R)`` solved three ways, and the optimal closed loop."""

    S: np.ndarray
    P: np.ndarray
    K: np.ndarray
    poles: np.ndarray
    S_scipy: np.ndarray
    K_scipy: np.ndarray
    S_hamiltonian: np.ndarray
    cond_S: float
    Acl: np.ndarray


@dataclass(frozen=True)
class _Observer:
    """A linear KKL observer ``z' = F z + G y, xhat = tau z`` with its immersion T."""

    F: np.ndarray
    G: np.ndarray
    T: np.ndarray
    tau: np.ndarray
    mode: str

    @property
    def Psi(self) -> np.ndarray:
        r"""The observer's output injection :math:`\Psi = \tau G`."""
        return self.tau @ self.G


@dataclass(frozen=True)
class _Conditioning:
    """The condition numbers that scale the tolerances of the observer's checks."""

    cond_T: float
    sep: float
    sep_op: float
    kappa_eig: float
    kappa_F: float


def _solve_filter(A, C, Q, R) -> _Filter:
    """Solve the filter ARE with python-control, scipy and the Hamiltonian, and form
    :math:`A - K_{opt}C`."""
    are = solve_filter_are(A, C, Q, R)
    S_sc, K_sc = solve_filter_are_scipy(A, C, Q, R)
    S_h, _ = solve_filter_are_hamiltonian(A, C, Q, R)
    return _Filter(S=are.S, P=are.P, K=are.K_opt, poles=are.poles, S_scipy=S_sc, K_scipy=K_sc,
                   S_hamiltonian=S_h, cond_S=float(np.linalg.cond(are.S)),
                   Acl=A - are.K_opt @ C)


def _filter_checks(A, C, Q, R, fl: _Filter, rtol: float) -> dict[str, Check]:
    """The identities of the ARE and of the optimal gain (tolerances through P scaled by
    cond S)."""
    S, P, K, cond_S = fl.S, fl.P, fl.K, fl.cond_S
    return {
        "filter_are_residual": _le(filter_are_residual(A, C, Q, R, S), rtol),
        "info_are_residual": _le(info_are_residual(A, C, Q, R, P), rtol * cond_S),
        "S_control_vs_scipy": _le(_rel_diff(S, fl.S_scipy), 10 * rtol),
        "S_control_vs_hamiltonian": _le(_rel_diff(S, fl.S_hamiltonian), 10 * rtol * cond_S),
        "K_control_vs_scipy": _le(_rel_diff(K, fl.K_scipy), 10 * rtol),
        "K_equals_Pinv_Ct_Rinv": _le(_rel_diff(np.linalg.solve(P, C.T @ np.linalg.inv(R)), K),
                                     rtol * cond_S),
        "closed_loop_hurwitz": _lt(float(np.max(np.linalg.eigvals(fl.Acl).real)), 0.0),
        "lyapunov_identity": _le(lyapunov_identity_residual(A, C, Q, R, P, K), rtol * cond_S),
    }


def _build_observer(A, C, fl: _Filter, T, F, G, tau, nz, seed: int) -> _Observer:
    """The observer to check: constructed from T when F is not given, else the user's F."""
    if F is not None:
        return _observer_of_F(A, C, fl, F, T, G, tau, seed)
    if G is not None:
        raise ShapeError("G was given without F; give both (a heuristic observer to "
                         "evaluate) or neither (a matched observer is constructed)")
    nx = A.shape[0]
    if T is None:
        T = random_well_conditioned(nx if nz is None else int(nz), nx, seed=seed)
    obs = lifted_observer(A, C, fl.K, T, tau)
    require_unique_sylvester(obs.F, A, C, built=True)
    return _Observer(F=obs.F, G=obs.G, T=obs.T, tau=obs.tau, mode="matched")


def _observer_of_F(A, C, fl: _Filter, F, T, G, tau, seed: int) -> _Observer:
    r"""The observer of a given F: matched (T intertwines F and :math:`A - K_{opt}C`, G = T
    K_opt) when G is not given and :math:`\sigma(A - K_{opt}C)\subseteq\sigma(F)`, else
    heuristic (T solved from (F, G), G seeded when not given)."""
    nx, ny = A.shape[0], C.shape[0]
    F = V.square(F, "F")
    nzF = F.shape[0]
    if nzF < nx:
        raise ShapeError(f"F must be nz x nz with nz >= nx = {nx}, got {F.shape}")
    if T is not None:
        raise ShapeError("give T or F, not both: T is solved from (F, G)")
    require_unique_sylvester(F, A, C, built=False)
    if G is None and spectrum_inclusion_error(fl.Acl, F) <= 1e-8:
        T = intertwiner(F, fl.Acl, seed=seed)
        G = T @ fl.K
        mode = "matched"
    else:
        G = controllable_injection(F, G, ny, seed=seed)
        T = solve_kkl_sylvester(F, G, A, C)
        check_conditioning(T, advice=_singular_T_advice(A, C))
        mode = "heuristic"
    T = np.asarray(T, float)
    tau = left_inverse(T) if tau is None else V.as_matrix(tau, "tau", shape=(nx, nzF))
    return _Observer(F=F, G=G, T=T, tau=tau, mode=mode)


def _conditioning(A, fl: _Filter, ob: _Observer) -> _Conditioning:
    """cond T (raising when T is unusable), the Sylvester separations and the eigenvalue
    conditions of :math:`A - K_{opt}C` and F."""
    F = ob.F
    return _Conditioning(
        cond_T=check_conditioning(ob.T),
        sep=spectral_separation(F, A),
        sep_op=sylvester_operator_separation(F, A),
        kappa_eig=eigenvalue_condition(fl.Acl),
        kappa_F=float(np.linalg.norm(F, 2)
                      / max(abs(np.max(np.linalg.eigvals(F).real)), 1e-300)))


def _observer_checks(A, C, fl: _Filter, ob: _Observer, cn: _Conditioning,
                     rtol: float) -> dict[str, Check]:
    """The Sylvester, left-inverse, gain and spectral identities of the observer (tolerances
    scaled by cond T and the Sylvester separation)."""
    F, G, T, tau, K, Acl = ob.F, ob.G, ob.T, ob.tau, fl.K, fl.Acl
    T_rec = solve_kkl_sylvester(F, G, A, C, method="control")
    T_sc = solve_kkl_sylvester(F, G, A, C, method="scipy")
    tol_T = rtol * cn.cond_T
    inter = [F @ T, -T @ Acl]
    return {
        "sylvester_residual": _le(sylvester_residual(T, F, G, A, C), tol_T),
        "T_recovered": _le(_rel_diff(T_rec, T), 10 * tol_T / cn.sep_op),
        "T_control_vs_scipy": _le(_rel_diff(T_rec, T_sc), 10 * tol_T / cn.sep_op),
        "left_inverse": _le(float(np.linalg.norm(tau @ T - np.eye(A.shape[0]))), tol_T),
        "psi_equals_K_opt": _le(_rel_diff(ob.Psi, K), 10 * tol_T),
        "F_T_equals_T_A_KC": _le(V.rel(np.linalg.norm(sum(inter)),
                                       sum(np.linalg.norm(x) for x in inter)), tol_T),
        "spectrum_F_contains_A_KC": _le(spectrum_inclusion_error(Acl, F),
                                        10 * tol_T * cn.kappa_eig),
        "F_hurwitz": _lt(float(np.max(np.linalg.eigvals(F).real)), 0.0),
    }


def _covariance_checks(A, C, Q, R, fl: _Filter, ob: _Observer, cn: _Conditioning,
                       rtol: float, hurwitz: bool) -> tuple[dict[str, Check], np.ndarray]:
    r"""The observer's error covariance :math:`\tau\Sigma_e\tau^\top` against S (equal, and
    not below it: Kalman optimality); NaN and a failed check when F is not Hurwitz."""
    nx, S = A.shape[0], fl.S
    tol_cov = 10 * (rtol * cn.cond_T) ** 2 / rtol * cn.kappa_F
    if not hurwitz:
        return ({"covariance_equals_S": Check(float("nan"), tol_cov, False)},
                np.full((nx, nx), np.nan))
    Sigma = kkl_error_covariance(ob.F, ob.G, ob.T, ob.tau, A, C, Q, R)
    gap = np.linalg.eigvalsh(Sigma - S)[0] / np.linalg.norm(S, 2)
    return ({"covariance_equals_S": _le(_rel_diff(Sigma, S), tol_cov),
             "kalman_optimality": _le(-gap, tol_cov)}, Sigma)


def _diagnostics(A, C, Q, R, fl: _Filter, ob: _Observer, cn: _Conditioning, Sigma,
                 hurwitz: bool) -> dict[str, Any]:
    """The condition numbers, the gain error, the transversal terms and the trace ratios of
    the report."""
    S, K, Psi = fl.S, fl.K, ob.Psi
    diag: dict[str, Any] = {"cond_S": fl.cond_S}
    if hurwitz:
        diag["trace_ratio_Sigma_over_S"] = float(np.trace(Sigma) / np.trace(S))
    diag.update({"sylvester_operator_separation": cn.sep_op,
                 "eigenvalue_condition_A_KC": cn.kappa_eig, "kappa_F": cn.kappa_F,
                 "cond_T": cn.cond_T, "sylvester_separation": cn.sep,
                 "psi_error_norm": float(np.linalg.norm(Psi - K, 2)),
                 "transversal_injection": transversal_injection(ob.G, ob.T, ob.tau),
                 "transversal_leak": transversal_leak(ob.F, ob.T, ob.tau)})
    try:
        Sig_psi = observer_error_covariance(A, C, Q, R, Psi)
        diag["trace_ratio_SigmaPsi_over_S"] = float(np.trace(Sig_psi) / np.trace(S))
    except LinearCheckError as exc:
        diag["trace_ratio_SigmaPsi_over_S"] = f"n/a ({exc.__class__.__name__})"
    return diag


def check(A, C, Q, R, T=None, F=None, G=None, *, tau=None, nz: int | None = None,
          seed: int = 0, rtol: float = RTOL) -> LinearCheckResult:
    r"""Solve the linear problem of Appendix A and verify every identity.

    Parameters
    ----------
    A : (nx, nx), C : (ny, nx), Q : (nx, nx) or float, R : (ny, ny) or float
        Plant and weights (a scalar weight q means q I).
    T : (nz, nx) array_like, optional
        Immersion of the matched observer (nz >= nx; nz > nx uses
        :func:`linear_check.latent.lifted_observer` with :math:`\tau = T^+`). Default: a seeded
        random well-conditioned ``nz x nx`` matrix (nz = ``nz`` or nx).
    F : (nz, nz) array_like, optional
        Latent dynamics to test instead. With ``G`` given, T solves the Sylvester equation and
        the observer is evaluated as is (``'heuristic'``); without ``G``, if
        :math:`\sigma(A-K_{opt}C)\subseteq\sigma(F)` a T with :math:`FT = T(A - K_{opt}C)` and
        ``G = T K_opt`` is constructed (``'matched'``), else a seeded controllable G is used.
    G : (nz, ny) array_like, optional
    tau : (nx, nz) array_like, optional
        Left inverse of T (default ``pinv(T)``).
    nz : int, optional
        Latent dimension of the default random T.
    seed : int
        Seed of the random T / G.
    rtol : float
        Base relative tolerance. Tolerances of quantities that go through an inverse are
        multiplied by the relevant condition number (cond S for P, cond T for the observer,
        1/separation for the Sylvester solution), printed with each check.

    Returns
    -------
    LinearCheckResult

    Raises
    ------
    SylvesterNotUniqueError
        :math:`\sigma(F)\cap\sigma(A)\neq\emptyset`; the message says which input to
        change (see :func:`require_unique_sylvester`).
    LinearCheckError
        Any other subclass, on bad input or an unsolvable problem (see
        :mod:`linear_check.errors`).
    """
    A, C, Q, R = V.plant(A, C, Q, R)
    fl = _solve_filter(A, C, Q, R)
    checks = _filter_checks(A, C, Q, R, fl, rtol)
    ob = _build_observer(A, C, fl, T, F, G, tau, nz, seed)
    cn = _conditioning(A, fl, ob)
    checks.update(_observer_checks(A, C, fl, ob, cn, rtol))
    hurwitz = checks["F_hurwitz"].passed
    cov, Sigma = _covariance_checks(A, C, Q, R, fl, ob, cn, rtol, hurwitz)
    checks.update(cov)
    diag = _diagnostics(A, C, Q, R, fl, ob, cn, Sigma, hurwitz)
    return LinearCheckResult(A, C, Q, R, fl.S, fl.P, fl.K, fl.poles, ob.T, ob.tau, ob.F, ob.G,
                             ob.Psi, Sigma, ob.mode, checks, diag)


def linearize_and_check(system, x_eq, Q, R, *, f_tol: float = 1e-8, **kwargs
                        ) -> LinearCheckResult:
    r"""Linear check of a :class:`kkl_casadi.SymbolicSystem` at an equilibrium.

    At :math:`f(x_{eq}) = 0` the Lie-derivative term of eq:PDRE vanishes for a constant
    field, so a correct :math:`\hat P^{-1}(x_{eq})` must equal the ARE covariance
    :math:`S` of the linearization :math:`(A_0, C_0) =` ``system.linearize(x_eq)``.

    Parameters
    ----------
    system : SymbolicSystem
        Needs ``nx``, ``f`` (casadi Function of x) and ``linearize(x) -> (A0, C0)``.
    x_eq : (nx,) array_like
    Q, R : weights as in :func:`check`.
    f_tol : float
        Largest accepted ``|f(x_eq)|_2 / max(1, |x_eq|_2)``.
    **kwargs
        Passed to :func:`check` (T, nz, seed, ...).

    Returns
    -------
    LinearCheckResult
        ``S`` is the oracle for :math:`\hat P^{-1}(x_{eq})`, ``K`` the optimal gain there;
        ``diagnostics`` holds ``x_eq`` and ``f_norm``.

    Raises
    ------
    NotEquilibriumError
        ``f(x_eq)`` is not zero.
    NotDetectableError, InformationMatrixSingularError, ...
        As :func:`check` (e.g. the reverse Duffing at 0 is not detectable).
    """
    x_eq = np.asarray(x_eq, dtype=np.float64).reshape(-1)
    nx = int(system.nx)
    if x_eq.shape != (nx,) or not np.all(np.isfinite(x_eq)):
        raise ShapeError(f"x_eq must be a finite vector of length {nx}, got {x_eq!r}")
    fx = np.asarray(system.f(x_eq), dtype=np.float64).reshape(-1)
    f_norm = float(np.linalg.norm(fx))
    if f_norm > f_tol * max(1.0, float(np.linalg.norm(x_eq))):
        raise NotEquilibriumError(
            f"x_eq = {x_eq.tolist()} is not an equilibrium of {getattr(system, 'name', '?')}: "
            f"|f(x_eq)| = {f_norm:.3e} > {f_tol:.0e}; use system.equilibria()")
    A0, C0 = system.linearize(x_eq)
    res = check(np.asarray(A0, float), np.asarray(C0, float), Q, R, **kwargs)
    res.diagnostics["x_eq"] = x_eq.tolist()
    res.diagnostics["f_norm"] = f_norm
    return res
