"""The interface every state estimator implements: :class:`Observer`.

An observer maps a measurement sequence to a state-estimate sequence,
``observer.simulate(y, xhat0, dt) -> xhat``:

* ``y``: Tensor ``(B, K, ny)``, the measurements y_0 ... y_{K-1}; the step from t_k to
  t_{k+1} uses y_k only (zero-order hold, the evaluation protocol of docs/design.md).
* ``xhat0``: Tensor ``(B, nx)``, the initial guess (a KKL observer starts at z_0 = T̂(x̂_0)).
* returns Tensor ``(B, K + 1, nx)``: x̂(t_0) ... x̂(t_K).

The learned KKL observers (:mod:`kkl_casadi.kkl`) and the baselines
(:mod:`kkl_casadi.evaluation.baselines`) all subclass it.
"""

from __future__ import annotations

import abc
import math
from typing import Any

import torch

from .errors import DataError, SystemDefinitionError

Tensor = torch.Tensor

__all__ = ["Observer", "torch_model"]


class Observer(abc.ABC):
    """Base class: a named state estimator driven by sampled measurements."""

    name: str = "observer"

    @abc.abstractmethod
    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """Run the observer on ``y`` (B, K, ny) from ``xhat0`` (B, nx); return (B, K+1, nx).

        Observers of systems with known inputs also take ``u=`` (B, K, nu), the input held
        over each step (:mod:`kkl_casadi.evaluation.inputs`)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"

    def check_inputs(self, y: Tensor, xhat0: Tensor, dt: float, *, nx: int | None = None,
                     ny: int | None = None) -> None:
        """Check the arguments of :meth:`simulate` and raise :class:`DataError` if unusable.

        ``y`` must be a finite floating tensor ``(B, K, ny)`` with K >= 1, ``xhat0`` a finite
        tensor ``(B, nx)`` of the same dtype and device, ``dt`` a positive finite number.
        """
        nx = getattr(self, "nx", None) if nx is None else nx
        ny = getattr(self, "ny", None) if ny is None else ny
        who = f"{self.name}.simulate"
        for key, val in (("y", y), ("xhat0", xhat0)):
            if not isinstance(val, torch.Tensor):
                raise DataError(f"{who}: {key} must be a torch.Tensor, got {type(val).__name__}")
            if not val.is_floating_point():
                raise DataError(f"{who}: {key} must be floating point, got {val.dtype}")
        if y.ndim != 3 or y.shape[1] < 1 or (ny is not None and y.shape[2] != ny):
            raise DataError(f"{who}: y must have shape (B, K>=1, ny={ny}), got {tuple(y.shape)}")
        if xhat0.ndim != 2 or (nx is not None and xhat0.shape[1] != nx):
            raise DataError(
                f"{who}: xhat0 must have shape (B, nx={nx}), got {tuple(xhat0.shape)}")
        if xhat0.shape[0] != y.shape[0]:
            raise DataError(f"{who}: y has {y.shape[0]} trajectories but xhat0 has "
                            f"{xhat0.shape[0]}")
        if y.dtype != xhat0.dtype or y.device != xhat0.device:
            raise DataError(f"{who}: y ({y.dtype}, {y.device}) and xhat0 ({xhat0.dtype}, "
                            f"{xhat0.device}) must share dtype and device")
        if not torch.isfinite(y).all():
            raise DataError(f"{who}: y contains NaN or inf (measurements must be finite)")
        if not torch.isfinite(xhat0).all():
            raise DataError(f"{who}: xhat0 contains NaN or inf")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (
                math.isfinite(dt) and dt > 0):
            raise DataError(f"{who}: dt must be a positive finite number, got {dt!r}")


def torch_model(system: Any):
    """Return the torch view (``.f``, ``.h``, ``.A``, ``.C`` modules) of ``system``.

    ``system`` is a :class:`kkl_casadi.SymbolicSystem` (its ``to_torch()`` is called) or an
    object that already has callable ``f`` and ``h`` attributes on tensors.
    """
    if hasattr(system, "to_torch"):
        return system.to_torch()
    if callable(getattr(system, "f", None)) and callable(getattr(system, "h", None)):
        return system
    raise SystemDefinitionError(
        f"{system!r} is neither a SymbolicSystem nor a torch model with f and h")
