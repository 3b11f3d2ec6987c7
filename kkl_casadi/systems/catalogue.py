"""Catalogue of benchmark systems, and resolution of user systems.

The paper's benchmarks (§6) with their training domains X and the evaluation boxes of the
standard protocol (docs/design.md), a generic linear plant, and 3-state chaotic systems so that
nothing in the toolkit is secretly two-dimensional.
"""

from __future__ import annotations

import importlib
import os
import sys

import casadi as ca
import numpy as np

from ..errors import SystemDefinitionError
from .symbolic import SymbolicSystem

__all__ = ["van_der_pol", "reverse_duffing", "linear", "lorenz", "rossler", "CATALOGUE",
           "get_system"]


def van_der_pol(mu: float = 1.0) -> SymbolicSystem:
    """Van der Pol: ẋ₁ = x₂, ẋ₂ = μ(1 − x₁²)x₂ − x₁, y = x₁; X = [−2.5, 2.5]×[−3.5, 3.5]."""
    x = ca.SX.sym("x", 2)
    f = ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])
    name = "vdp" if mu == 1.0 else f"vdp_mu{mu:g}"
    return SymbolicSystem(x, f, x[0], domain=([-2.5, -3.5], [2.5, 3.5]), name=name,
                          init_box=([-2.0, -3.0], [2.0, 3.0]))


def reverse_duffing() -> SymbolicSystem:
    """Reverse Duffing: ẋ₁ = x₂³, ẋ₂ = −x₁, y = x₁; X = [−4, 4]²."""
    x = ca.SX.sym("x", 2)
    f = ca.vertcat(x[1] ** 3, -x[0])
    return SymbolicSystem(x, f, x[0], domain=([-4.0, -4.0], [4.0, 4.0]), name="duffing",
                          init_box=([-2.0, -2.0], [2.0, 2.0]))


def linear(A, C, domain=None, *, name: str = "linear") -> SymbolicSystem:
    """Linear plant ẋ = Ax, y = Cx (default domain [−2, 2]^nx)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.atleast_2d(np.asarray(C, dtype=float))
    nx = A.shape[0]
    if A.shape != (nx, nx):
        raise SystemDefinitionError(f"A must be square, got shape {A.shape}")
    if C.ndim != 2 or C.shape[1] != nx:
        raise SystemDefinitionError(f"C must have {nx} columns (one per state), got shape "
                                    f"{C.shape}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(C))):
        raise SystemDefinitionError("A and C must be finite")
    x = ca.SX.sym("x", nx)
    f = ca.mtimes(ca.DM(A), x)
    h = ca.mtimes(ca.DM(C), x)
    if domain is None:
        domain = ([-2.0] * nx, [2.0] * nx)
    return SymbolicSystem(x, f, h, domain=domain, name=name)


def lorenz(sigma: float = 10.0, rho: float = 28.0, beta: float = 8.0 / 3.0) -> SymbolicSystem:
    """Lorenz: ẋ = σ(x₂ − x₁), x₁(ρ − x₃) − x₂, x₁x₂ − βx₃; y = x₁."""
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(sigma * (x[1] - x[0]), x[0] * (rho - x[2]) - x[1], x[0] * x[1] - beta * x[2])
    return SymbolicSystem(x, f, x[0], domain=([-20.0, -25.0, 0.0], [20.0, 25.0, 50.0]),
                          name="lorenz")


def rossler(a: float = 0.2, b: float = 0.2, c: float = 5.7) -> SymbolicSystem:
    """Rössler: ẋ = −x₂ − x₃, x₁ + a x₂, b + x₃(x₁ − c); y = x₂."""
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(-x[1] - x[2], x[0] + a * x[1], b + x[2] * (x[0] - c))
    return SymbolicSystem(x, f, x[1], domain=([-12.0, -12.0, 0.0], [12.0, 12.0, 25.0]),
                          name="rossler")


CATALOGUE = {
    "vdp": van_der_pol,
    "van_der_pol": van_der_pol,
    "duffing": reverse_duffing,
    "reverse_duffing": reverse_duffing,
    "lorenz": lorenz,
    "rossler": rossler,
}


def get_system(spec) -> SymbolicSystem:
    """Resolve a catalogue name (``vdp``, ``duffing``, ...) or ``package.module:function``.

    The module is imported from ``sys.path`` with the current folder added at its end (so
    ``kkl-casadi run my_plants:pendulum`` finds ``./my_plants.py``).

    Raises
    ------
    SystemDefinitionError
        Unknown name, unimportable module, or a callable that does not return a
        :class:`SymbolicSystem`.
    """
    if isinstance(spec, SymbolicSystem):
        return spec
    if not isinstance(spec, str) or not spec:
        raise SystemDefinitionError(f"a system is a catalogue name or 'module:function', got "
                                    f"{spec!r}")
    if ":" not in spec:
        try:
            return CATALOGUE[spec]()
        except KeyError:
            raise SystemDefinitionError(
                f"unknown system {spec!r}; catalogue: {sorted(CATALOGUE)}, or give "
                "'package.module:function' returning a SymbolicSystem") from None
    mod_name, _, fn_name = spec.partition(":")
    if os.getcwd() not in sys.path and "" not in sys.path:
        # a module in the current folder is found by the installed script too (appended, so
        # it never shadows an installed package)
        sys.path.append(os.getcwd())
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise SystemDefinitionError(f"cannot import module {mod_name!r} of system {spec!r}: "
                                    f"{exc}") from exc
    fn = getattr(mod, fn_name, None)
    if not callable(fn):
        raise SystemDefinitionError(f"{mod_name!r} has no callable {fn_name!r}")
    system = fn()
    if not isinstance(system, SymbolicSystem):
        raise SystemDefinitionError(f"{spec} returned {type(system).__name__}, not a "
                                    "kkl_casadi.SymbolicSystem")
    return system
