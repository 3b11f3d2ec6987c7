"""Small plants shared by the tests."""

import casadi as ca

from kkl_casadi import systems


def oscillator(domain_hi: float = 2.0) -> systems.SymbolicSystem:
    """Harmonic oscillator x₁' = x₂, x₂' = −x₁ (|x| is conserved along its trajectories),
    started on the unit circle; ``domain_hi`` cuts the domain at x₁ ≤ domain_hi."""
    x = ca.SX.sym("x", 2)
    return systems.SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0],
                                  domain=([-2.0, -2.0], [domain_hi, 2.0]), name="oscillator",
                                  init_box=([0.999, -1e-3], [1.001, 1e-3]))
