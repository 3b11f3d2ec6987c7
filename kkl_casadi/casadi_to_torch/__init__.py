"""CasADi → torch: the generated functions exported for the learning stages.

:func:`to_torch` translates the SX algorithm of a ``casadi.Function`` into straight-line torch
code (batched, float32/float64, CPU/GPU, differentiable to any order); :mod:`.ops` is the table
of CasADi operations it knows.
"""

from .generate import TorchFunction, to_torch

__all__ = ["TorchFunction", "to_torch"]
