"""Small plants and stand-ins shared by the tests."""

import casadi as ca

from kkl_casadi import systems


def oscillator(domain_hi: float = 2.0) -> systems.SymbolicSystem:
    """Harmonic oscillator x₁' = x₂, x₂' = −x₁ (|x| is conserved along its trajectories),
    started on the unit circle; ``domain_hi`` cuts the domain at x₁ ≤ domain_hi."""
    x = ca.SX.sym("x", 2)
    return systems.SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0],
                                  domain=([-2.0, -2.0], [domain_hi, 2.0]), name="oscillator",
                                  init_box=([0.999, -1e-3], [1.001, 1e-3]))


class NoJit:
    """CasADi as a machine without a C compiler sees it: every ``casadi.Function`` built with
    ``jit`` raises CasADi's error (put it where the module under test looks ``ca`` up)."""

    SX = ca.SX

    def __getattr__(self, k):
        return getattr(ca, k)

    @staticmethod
    def Function(*args):
        if len(args) > 3 and args[3].get("jit"):
            raise RuntimeError("compiler 'shell' failed: cc: not found")
        return ca.Function(*args)
