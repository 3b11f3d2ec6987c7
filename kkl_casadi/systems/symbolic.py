"""Symbolic stage: a nonlinear system ẋ = f(x), y = h(x) written in CasADi SX.

From ``f`` and ``h`` the :class:`SymbolicSystem` derives, as ``casadi.Function`` s of ``x``:
``A(x) = ∂f/∂x`` and ``C(x) = ∂h/∂x`` (dense), Lie derivatives ``L_f^k h``, the Lie derivative
along f of a matrix field (the ``L_f P`` term of eq:PDRE), the observability map and its
Jacobian, equilibria and linearizations.  :meth:`SymbolicSystem.to_torch` exports ``f, h, A, C``
to torch modules (:func:`kkl_casadi.to_torch`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
import casadi as ca
import numpy as np
from torch import nn

from ..errors import SystemDefinitionError
from ..export import to_torch

__all__ = ["SymbolicSystem", "TorchSystem", "is_detectable"]


def _as_sx(expr, what: str) -> ca.SX:
    if isinstance(expr, (list, tuple)):
        try:
            expr = ca.vertcat(*expr)
        except Exception as exc:  # noqa: BLE001
            raise SystemDefinitionError(f"{what}: cannot stack {expr!r} into a column") from exc
    if isinstance(expr, (int, float, np.ndarray, ca.DM)):
        expr = ca.SX(ca.DM(expr))
    if isinstance(expr, ca.MX):
        raise SystemDefinitionError(f"{what} is an MX expression; write the model with "
                                    "casadi.SX symbols (SX.sym)")
    if not isinstance(expr, ca.SX):
        raise SystemDefinitionError(f"{what} must be a casadi.SX expression, got "
                                    f"{type(expr).__name__}")
    return expr


def _check_free(expr: ca.SX, x: ca.SX, what: str) -> None:
    names = {str(s) for s in ca.symvar(x)}
    free = [str(s) for s in ca.symvar(expr) if str(s) not in names]
    if free:
        raise SystemDefinitionError(
            f"{what} depends on symbols {free} that are not state components; substitute "
            "numeric values for parameters (or make them states)")


def is_detectable(A0: np.ndarray, C0: np.ndarray) -> tuple[bool, str]:
    """PBH test: ``(A0, C0)`` is detectable iff ``rank [λI − A0; C0] = n`` for Re λ ≥ 0.

    The one detectability test of the project (:func:`linear_check.riccati.check_detectable`,
    relative threshold ``linear_check.riccati.PBH_RTOL``).

    Returns
    -------
    detectable : bool
    reason : str
        Empty when detectable, otherwise names the undetectable eigenvalue(s).
    """
    from linear_check import NotDetectableError
    from linear_check.riccati import check_detectable

    try:
        check_detectable(np.atleast_2d(np.asarray(A0, float)), np.atleast_2d(np.asarray(C0, float)))
    except NotDetectableError as exc:
        return False, str(exc)
    return True, ""


@dataclass
class TorchSystem:
    """The exported torch modules of a :class:`SymbolicSystem`.

    ``f(x) (..., nx)``, ``h(x) (..., ny)``, ``A(x) (..., nx, nx)``, ``C(x) (..., ny, nx)``.
    """
    f: nn.Module
    h: nn.Module
    A: nn.Module
    C: nn.Module
    nx: int
    ny: int
    name: str


class SymbolicSystem:
    """A nonlinear system ``ẋ = f(x), y = h(x)`` on a box domain, in CasADi SX.

    Parameters
    ----------
    x : casadi.SX
        Dense column of ``nx`` distinct symbols.
    f : casadi.SX
        Drift, ``nx`` entries depending on ``x`` only.
    h : casadi.SX
        Output map, ``ny ≥ 1`` entries depending on ``x`` only.
    domain : (lower, upper)
        Box ``X`` (the paper's compact set), sequences of length ``nx`` with lower < upper.
    name : str
        A short identifier (used in file names and metrics).
    init_box : (lower, upper), optional
        Box of initial states for evaluation; default: the domain shrunk by 0.8 about its centre.

    Attributes
    ----------
    nx, ny, name, domain, init_box
    f, h, A, C : casadi.Function
        ``f(x)``, ``h(x)``, ``A(x) = ∂f/∂x`` and ``C(x) = ∂h/∂x`` (dense outputs).
    x, f_expr, h_expr : casadi.SX
        The symbolic state and expressions.
    """

    def __init__(self, x, f, h, *, domain, name: str = "system", init_box=None):
        if not isinstance(x, ca.SX):
            raise SystemDefinitionError(
                f"x must be a casadi.SX column of symbols (SX.sym('x', n)), got "
                f"{type(x).__name__}")
        if not x.is_column() or x.numel() < 1 or not x.is_dense():
            raise SystemDefinitionError(f"x must be a dense column vector, got shape {x.shape}")
        if not x.is_valid_input():
            raise SystemDefinitionError("x must consist of pure symbols (SX.sym), not "
                                        "expressions")
        names = [str(s) for s in ca.symvar(x)]
        if len(names) != x.numel() or len(set(names)) != len(names):
            raise SystemDefinitionError(f"the symbols of x must be distinct, got {names}")
        f = _as_sx(f, "f")
        h = _as_sx(h, "h")
        nx = x.numel()
        if f.numel() != nx or not (f.is_column() or f.is_row()):
            raise SystemDefinitionError(f"f must have {nx} entries (one per state), got shape "
                                        f"{f.shape}")
        if h.numel() < 1 or not (h.is_column() or h.is_row()):
            raise SystemDefinitionError(f"h must be a vector with at least one entry, got "
                                        f"shape {h.shape}")
        f = ca.densify(ca.reshape(f, nx, 1))
        h = ca.densify(ca.reshape(h, h.numel(), 1))
        _check_free(f, x, "f")
        _check_free(h, x, "h")
        self.x, self.f_expr, self.h_expr = x, f, h
        self.nx, self.ny = nx, h.numel()
        if not isinstance(name, str) or not name:
            raise SystemDefinitionError("name must be a non-empty string")
        self.name = name
        self.domain = self._box(domain, "domain")
        if init_box is None:
            c = 0.5 * (self.domain[0] + self.domain[1])
            r = 0.5 * (self.domain[1] - self.domain[0])
            init_box = (c - 0.8 * r, c + 0.8 * r)
        self.init_box = self._box(init_box, "init_box")
        self.f = ca.Function("f", [x], [f], ["x"], ["f"])
        self.h = ca.Function("h", [x], [h], ["x"], ["h"])
        self.A = ca.Function("A", [x], [ca.densify(ca.jacobian(f, x))], ["x"], ["A"])
        self.C = ca.Function("C", [x], [ca.densify(ca.jacobian(h, x))], ["x"], ["C"])
        self._torch = None

    def _box(self, box, what):
        try:
            lo, hi = box
            lo = np.asarray(lo, dtype=float).reshape(-1)
            hi = np.asarray(hi, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise SystemDefinitionError(f"{what} must be a (lower, upper) pair of sequences of "
                                        f"length {self.nx}") from exc
        if lo.size != self.nx or hi.size != self.nx:
            raise SystemDefinitionError(f"{what} bounds must have length nx={self.nx}, got "
                                        f"{lo.size} and {hi.size}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise SystemDefinitionError(f"{what} bounds must be finite")
        if not np.all(lo < hi):
            raise SystemDefinitionError(f"{what}: need lower < upper in every component, got "
                                        f"{lo} and {hi}")
        return lo, hi

    # ------------------------------------------------------------------ derived symbols
    def _expr_of(self, expr, what="expr") -> ca.SX:
        if isinstance(expr, ca.Function):
            if expr.n_in() != 1 or expr.size1_in(0) != self.nx:
                raise SystemDefinitionError(f"{what}: a Function of x alone ({self.nx}x1) "
                                            "is expected")
            if not expr.is_a("SXFunction"):
                expr = expr.expand()
            expr = expr(self.x)
        expr = _as_sx(expr, what)
        _check_free(expr, self.x, what)
        return expr

    def lie_derivative_expr(self, expr, order: int = 1) -> ca.SX:
        """Symbolic ``L_f^order expr`` (repeated ``jtimes`` along f); any shape."""
        if not isinstance(order, (int, np.integer)) or order < 0:
            raise SystemDefinitionError(f"order must be a non-negative integer, got {order!r}")
        e = self._expr_of(expr)
        shape = e.shape
        v = ca.vec(e)
        for _ in range(int(order)):
            v = ca.jtimes(v, self.x, self.f_expr)
        return ca.reshape(v, shape[0], shape[1])

    def lie_derivative(self, expr=None, order: int = 1) -> ca.Function:
        """``L_f^order expr`` as a ``casadi.Function`` of x (default expr: h).

        ``L_f^0 e = e``, ``L_f^{k+1} e = ∂(L_f^k e)/∂x · f``.
        """
        e = self.h_expr if expr is None else expr
        out = ca.densify(self.lie_derivative_expr(e, order))
        return ca.Function(f"L{order}f", [self.x], [out], ["x"], ["Lf"])

    def lie_derivative_matrix(self, M) -> ca.Function:
        """``L_f M(x) = Σ_i ∂M/∂x_i f_i(x)`` for a matrix field M (the L_f P term of eq:PDRE).

        ``M`` is an SX matrix expression in x or a ``casadi.Function`` of x.
        """
        out = ca.densify(self.lie_derivative_expr(M, 1))
        return ca.Function("LfM", [self.x], [out], ["x"], ["LfM"])

    def observability_map(self, order: int | None = None) -> ca.Function:
        """``O(x) = [h; L_f h; ...; L_f^order h]`` (default order nx − 1)."""
        order = self.nx - 1 if order is None else order
        rows = [self.lie_derivative_expr(self.h_expr, k) for k in range(order + 1)]
        return ca.Function("obs", [self.x], [ca.densify(ca.vertcat(*rows))], ["x"], ["O"])

    def observability_jacobian(self, order: int | None = None) -> ca.Function:
        """``∂O/∂x`` of :meth:`observability_map`."""
        O = self.observability_map(order)(self.x)
        return ca.Function("dobs", [self.x], [ca.densify(ca.jacobian(O, self.x))], ["x"],
                           ["dO"])

    # ------------------------------------------------------------------ numerics
    def _point(self, x0) -> np.ndarray:
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.size != self.nx:
            raise SystemDefinitionError(f"a state of {self.name} has {self.nx} entries, got "
                                        f"{x0.size}")
        if not np.all(np.isfinite(x0)):
            raise SystemDefinitionError(f"state {x0} is not finite")
        return x0

    def linearize(self, x0) -> tuple[np.ndarray, np.ndarray]:
        """``(A(x0), C(x0))`` as numpy arrays."""
        x0 = self._point(x0)
        return np.array(self.A(x0), dtype=float), np.array(self.C(x0), dtype=float)

    def equilibria(self, *, n_starts: int = 64, seed: int = 0, tol: float = 1e-10,
                   ) -> list[np.ndarray]:
        """Equilibria ``f(x) = 0`` inside the domain, found by Newton from seeded starts.

        Returns distinct points (sorted by norm), each refined to ``|f| ≤ tol``.
        """
        from scipy.optimize import root

        lo, hi = self.domain
        rng = np.random.default_rng(seed)
        starts = [0.5 * (lo + hi), np.clip(np.zeros(self.nx), lo, hi)]
        starts += list(lo + (hi - lo) * rng.random((n_starts, self.nx)))
        found: list[np.ndarray] = []
        scale = float(np.max(hi - lo))
        for s in starts:
            sol = root(lambda v: np.array(self.f(v), dtype=float).ravel(), s,
                       jac=lambda v: np.array(self.A(v), dtype=float), method="hybr",
                       options={"xtol": 1e-13})
            xe = sol.x
            if not np.all(np.isfinite(xe)) or np.any(xe < lo) or np.any(xe > hi):
                continue
            if np.linalg.norm(np.array(self.f(xe), dtype=float)) > tol:
                continue
            if all(np.linalg.norm(xe - e) > 1e-6 * scale for e in found):
                found.append(xe)
        found.sort(key=lambda e: float(np.linalg.norm(e)))
        # exact zeros print nicely and compare exactly
        return [np.where(np.abs(e) < 1e-12 * scale, 0.0, e) for e in found]

    def is_detectable_at(self, x0) -> bool:
        """PBH test of the linearization at x0 (:func:`is_detectable`)."""
        return is_detectable(*self.linearize(x0))[0]

    @property
    def fingerprint(self) -> str:
        """A hash of the model (state names, f, h, domain): identifies checkpoints."""
        text = "|".join([self.name, str(self.x), str(self.f_expr), str(self.h_expr),
                         repr(self.domain[0].tolist()), repr(self.domain[1].tolist())])
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_torch(self) -> TorchSystem:
        """Exported torch modules ``f, h, A, C`` (built once, then cached)."""
        if self._torch is None:
            self._torch = TorchSystem(to_torch(self.f), to_torch(self.h), to_torch(self.A),
                                      to_torch(self.C), self.nx, self.ny, self.name)
        return self._torch

    def __repr__(self) -> str:
        return (f"SymbolicSystem(name={self.name!r}, nx={self.nx}, ny={self.ny}, "
                f"domain=({self.domain[0].tolist()}, {self.domain[1].tolist()}))")

