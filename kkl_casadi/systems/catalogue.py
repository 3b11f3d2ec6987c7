"""Catalogue of benchmark systems, and resolution of user systems.

The paper's benchmarks (§6) with their training domains X and the evaluation boxes of the
standard protocol (docs/design.md), a generic linear plant, and 3-state chaotic systems so that
nothing in the toolkit is secretly two-dimensional.
"""

from __future__ import annotations

import importlib
import math
import os
import sys

import casadi as ca
import numpy as np

from ..errors import SystemDefinitionError
from .symbolic import SymbolicSystem

__all__ = ["CATALOGUE", "QUADRUPLE_TANK", "forced_van_der_pol", "get_system", "linear", "lorenz",
           "quadruple_tank",
           "reverse_duffing", "rossler", "van_der_pol", "van_der_pol_cubic"]


def van_der_pol(mu: float = 1.0) -> SymbolicSystem:
    """Van der Pol: ẋ₁ = x₂, ẋ₂ = μ(1 − x₁²)x₂ − x₁, y = x₁; X = [−2.5, 2.5]×[−3.5, 3.5]."""
    x = ca.SX.sym("x", 2)
    f = ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])
    name = "vdp" if mu == 1.0 else f"vdp_mu{mu:g}"
    return SymbolicSystem(x, f, x[0], domain=([-2.5, -3.5], [2.5, 3.5]), name=name,
                          init_box=([-2.0, -3.0], [2.0, 3.0]))


def van_der_pol_cubic(mu: float = 1.0) -> SymbolicSystem:
    """Van der Pol with a cubic sensor, y = x₁³: the benchmark where the EKF fails.

    The state and domains are those of :func:`van_der_pol`; only the output changes.  The
    sensor gain ∂h/∂x₁ = 3x₁² vanishes at x₁ = 0 and reaches 19 at the edge of the box, so an
    EKF's gain collapses near x₁ = 0 and is huge far from it, and a share of the EKF runs from
    the standard initial box diverge (docs/results.md, benchmarks/bench_ekf_failure.py).  The
    rank test reports it as weakly observable (badly conditioned near x₁ = 0).
    """
    x = ca.SX.sym("x", 2)
    f = ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0])
    return SymbolicSystem(x, f, x[0] ** 3, domain=([-2.5, -3.5], [2.5, 3.5]),
                          name="vdp_cubic", init_box=([-2.0, -3.0], [2.0, 3.0]))


def forced_van_der_pol(mu: float = 1.0, u_max: float = 1.0) -> SymbolicSystem:
    """Forced Van der Pol, ẍ − μ(1 − x²)ẋ + x = u: ẋ₁ = x₂, ẋ₂ = μ(1 − x₁²)x₂ − x₁ + u, y = x₁.

    The known input u ∈ [−u_max, u_max] (``input_domain``); the domain of
    :func:`van_der_pol` widened to [−3, 3] × [−5, 5], so that it holds the forced orbits from
    the same initial box under the protocol's multisine (Tests M and W simulated).
    """
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    f = ca.vertcat(x[1], mu * (1 - x[0] ** 2) * x[1] - x[0] + u[0])
    return SymbolicSystem(x, f, x[0], u=u, input_domain=([-u_max], [u_max]),
                          domain=([-3.0, -5.0], [3.0, 5.0]), name="forced_vdp",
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


#: Johansson's quadruple tank, minimum-phase setting P− (IEEE TCST 8(3), 2000, Table I–II):
#: tank areas A_i (cm²), outlet areas a_i (cm²), pump gains k_i (cm³/(V s)), valve splits γ_i,
#: sensor gain k_c (V/cm), g (cm/s²) and the pump voltages v_i (V) of the operating point
QUADRUPLE_TANK = {"A": (28.0, 32.0, 28.0, 32.0), "a": (0.071, 0.057, 0.071, 0.057),
                  "k": (3.33, 3.35), "gamma": (0.70, 0.60), "kc": 0.50, "g": 981.0,
                  "v": (3.0, 3.0)}


def quadruple_tank(time_unit: float = 10.0, *, pumps: bool = False,
                   level_eps: float = 1e-3) -> SymbolicSystem:
    """Johansson's quadruple-tank process: 4 levels, the 2 lower ones measured (nx=4, ny=2).

    Two pumps at constant voltages ``v₁, v₂`` feed the tanks crosswise (a share γ₁ of pump 1
    to tank 1, the rest to tank 4; γ₂ of pump 2 to tank 2, the rest to tank 3); tanks 3 and 4
    drain into 1 and 2 (Torricelli outflow ``a_i √(2 g h_i)``)::

        ḣ₁ = −a₁/A₁ √(2gh₁) + a₃/A₁ √(2gh₃) + γ₁k₁v₁/A₁
        ḣ₂ = −a₂/A₂ √(2gh₂) + a₄/A₂ √(2gh₄) + γ₂k₂v₂/A₂
        ḣ₃ = −a₃/A₃ √(2gh₃) + (1 − γ₂)k₂v₂/A₃
        ḣ₄ = −a₄/A₄ √(2gh₄) + (1 − γ₁)k₁v₁/A₄,        y = k_c (h₁, h₂)  [V]

    with the parameters :data:`QUADRUPLE_TANK` (setting P−, operating point near
    h⁰ = (12.3, 12.8, 1.6, 1.4) cm).  With ``pumps=True`` the voltages are the known inputs
    ``u = (v₁, v₂) ∈ [2, 4]²`` V (name ``quadtank_pumps``) instead of constants.  Time is
    counted in units of ``time_unit`` seconds (the
    tanks' time constants are 23–90 s; with 10 s they become 2.3–9 units, so that the standard
    30-unit protocol covers the transients).  The domain keeps every level positive (√h is
    smooth there) and contains the trajectories from the initial box, which surrounds h⁰.

    Learned maps and sigma points are evaluated a little outside the domain, where a level may
    be negative and √h undefined; so √h is replaced by its smooth odd extension
    ``s(h) = h (h² + ε²)^(−1/4)`` (``ε = level_eps``), which differs from √h by less than
    ε²/(4h²) relative — below 10⁻⁶ on the domain (h ≥ 0.5) for the default ε = 10⁻³;
    ``level_eps=0`` gives √h itself.
    """
    p = QUADRUPLE_TANK
    h = ca.SX.sym("h", 4)
    A, a, k, gam, g = p["A"], p["a"], p["k"], p["gamma"], p["g"]
    u = ca.SX.sym("v", 2) if pumps else None
    v1, v2 = (u[0], u[1]) if pumps else p["v"]
    eps = float(level_eps)
    if not (math.isfinite(eps) and eps >= 0):
        raise SystemDefinitionError(f"level_eps must be a finite number >= 0, got {level_eps!r}")

    def root(v):
        return ca.sqrt(v) if eps == 0 else v * (v ** 2 + eps ** 2) ** (-0.25)
    q = [a[i] * math.sqrt(2 * g) * root(h[i]) for i in range(4)]
    f = ca.vertcat((-q[0] + q[2] + gam[0] * k[0] * v1) / A[0],
                   (-q[1] + q[3] + gam[1] * k[1] * v2) / A[1],
                   (-q[2] + (1 - gam[1]) * k[1] * v2) / A[2],
                   (-q[3] + (1 - gam[0]) * k[0] * v1) / A[3]) * float(time_unit)
    y = p["kc"] * ca.vertcat(h[0], h[1])
    extra = {"u": u, "input_domain": ([2.0, 2.0], [4.0, 4.0])} if pumps else {}
    return SymbolicSystem(h, f, y, domain=([4.0, 4.0, 0.5, 0.5], [22.0, 22.0, 3.5, 3.5]),
                          name="quadtank_pumps" if pumps else "quadtank",
                          init_box=([7.0, 7.0, 0.9, 0.9], [18.0, 18.0, 2.7, 2.7]), **extra)


def lorenz(sigma: float = 10.0, rho: float = 28.0, beta: float = 8.0 / 3.0) -> SymbolicSystem:
    """Lorenz: ẋ = σ(x₂ − x₁), x₁(ρ − x₃) − x₂, x₁x₂ − βx₃; y = x₁.

    Initial box [−16, 16] × [−20, 20] × [5, 45]; the domain [−22, 22] × [−30, 30] × [0, 52]
    was chosen to contain the trajectories from that box, attractor included, with a margin
    (simulated for 30 s, also under Test W).
    """
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(sigma * (x[1] - x[0]), x[0] * (rho - x[2]) - x[1], x[0] * x[1] - beta * x[2])
    return SymbolicSystem(x, f, x[0], domain=([-22.0, -30.0, 0.0], [22.0, 30.0, 52.0]),
                          name="lorenz", init_box=([-16.0, -20.0, 5.0], [16.0, 20.0, 45.0]))


def rossler(a: float = 0.2, b: float = 0.2, c: float = 5.7) -> SymbolicSystem:
    """Rössler: ẋ = −x₂ − x₃, x₁ + a x₂, b + x₃(x₁ − c); y = x₂.

    Initial box [−6, 6]² × [0, 2] (the attractor's disc, where x₃ stays small between its
    spikes); the domain [−12, 14] × [−14, 11] × [−0.5, 40] was chosen to contain the
    trajectories from it, spikes included (simulated for 30 s, also under Test W; x₃ > 0
    without noise, since ẋ₃ = b > 0 at x₃ = 0, and process noise can push it just below).
    """
    x = ca.SX.sym("x", 3)
    f = ca.vertcat(-x[1] - x[2], x[0] + a * x[1], b + x[2] * (x[0] - c))
    return SymbolicSystem(x, f, x[1], domain=([-12.0, -14.0, -0.5], [14.0, 11.0, 40.0]),
                          name="rossler", init_box=([-6.0, -6.0, 0.0], [6.0, 6.0, 2.0]))


CATALOGUE = {
    "vdp": van_der_pol,
    "van_der_pol": van_der_pol,
    "vdp_cubic": van_der_pol_cubic,
    "duffing": reverse_duffing,
    "reverse_duffing": reverse_duffing,
    "lorenz": lorenz,
    "rossler": rossler,
    "quadtank": quadruple_tank,
    "quadruple_tank": quadruple_tank,
    "quadtank_pumps": lambda: quadruple_tank(pumps=True),
    "forced_vdp": forced_van_der_pol,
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
