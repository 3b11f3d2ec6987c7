"""Stage 0 — the symbolic system and the catalogue.

:class:`SymbolicSystem` holds ``f``, ``h`` (CasADi SX) and generates ``A = ∂f/∂x``,
``C = ∂h/∂x``, Lie derivatives, the observability map and equilibria; the catalogue holds the
paper's plants (``van_der_pol``, ``reverse_duffing``) and a few more (the cubic-sensor Van der
Pol, the quadruple tank with nx = 4 and ny = 2, Lorenz, Rössler, the Quanser Qube-Servo 2 of
the shipped recordings), looked up by :func:`get_system` (a catalogue name or
``package.module:function``).
"""

from .catalogue import (CATALOGUE, get_system, linear, lorenz, quadruple_tank, qube_servo2,
                        reverse_duffing, rossler, van_der_pol, van_der_pol_cubic, vdp_chain)
from .symbolic import ObservabilityCheck, SymbolicSystem, TorchSystem

__all__ = ["CATALOGUE", "ObservabilityCheck", "SymbolicSystem", "TorchSystem", "get_system",
           "linear", "lorenz", "quadruple_tank", "qube_servo2", "reverse_duffing", "rossler",
           "van_der_pol", "van_der_pol_cubic", "vdp_chain"]
