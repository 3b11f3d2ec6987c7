"""Stage 0 — the symbolic system and the catalogue.

:class:`SymbolicSystem` holds ``f``, ``h`` (CasADi SX) and generates ``A = ∂f/∂x``,
``C = ∂h/∂x``, Lie derivatives, the observability map and equilibria; the catalogue holds the
paper's plants (``van_der_pol``, ``reverse_duffing``) and a few more, looked up by
:func:`get_system` (a catalogue name or ``package.module:function``).
"""

from .catalogue import CATALOGUE, get_system, linear, lorenz, reverse_duffing, rossler, van_der_pol
from .symbolic import SymbolicSystem, TorchSystem

__all__ = ["CATALOGUE", "SymbolicSystem", "TorchSystem", "get_system", "linear", "lorenz",
           "reverse_duffing", "rossler", "van_der_pol"]
