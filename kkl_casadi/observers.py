"""Observers behind one interface.

An observer maps a measurement sequence to a state-estimate sequence:

``observer.simulate(y, xhat0, dt) -> xhat``

* ``y``: Tensor ``(B, K, ny)``, the measurements y_0 ... y_{K-1}; the step from t_k to
  t_{k+1} uses y_k only (zero-order hold, DESIGN.md protocol).
* ``xhat0``: Tensor ``(B, nx)``, the initial guess (a KKL observer starts at z_0 = T̂(x̂_0)).
* returns Tensor ``(B, K + 1, nx)``: x̂(t_0) ... x̂(t_K).

Adding an observer is one subclass of :class:`Observer` that implements ``simulate``.
"""

from __future__ import annotations

import abc

import torch

Tensor = torch.Tensor


class Observer(abc.ABC):
    """Base class: a named state estimator driven by sampled measurements."""

    name: str = "observer"

    @abc.abstractmethod
    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """Run the observer on ``y`` (B, K, ny) from ``xhat0`` (B, nx); return (B, K+1, nx)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"
