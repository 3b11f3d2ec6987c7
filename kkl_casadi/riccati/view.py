"""Stage 1's view of a system: with known inputs, the joint space ``ξ = (x, u)``, the input
frozen.

The learning stages treat a known input the quasi-static way: at every sample ``(x, u)`` of
``domain × input_domain`` the model is the autonomous system ``ẋ = f(x, u)``, ``u̇ = 0``.  The
stage-1 network ``P̂⁻¹(x, u)`` then solves the PDRE of that frozen system,

.. math::  -∂_x \\hat P^{-1}(x, u)\\, f(x, u) + \\hat P^{-1} A(x, u)^T + A(x, u) \\hat P^{-1}
           - \\hat P^{-1} C(x, u)^T R^{-1} C(x, u) \\hat P^{-1} + Q = 0 ,

i.e. eq:P_residual with ``L_f`` the derivative along ``(f(x, u), 0)`` — the time derivative
of ``u`` is neglected (exact for constant inputs, an approximation for varying ones, whose
cost ``benchmarks/bench_inputs.py`` measures).  :class:`FrozenInputView` gives that system in
the form stage 1 uses for an autonomous one: callables of one joint tensor ``ξ (..., nx+nu)``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .equilibria import detectable_equilibria

__all__ = ["FrozenInputView", "joint_domain", "stage1_view"]

Tensor = torch.Tensor


def joint_domain(system) -> tuple[np.ndarray, np.ndarray]:
    """``domain × input_domain`` as one box of length ``nx + nu`` (the domain alone without
    inputs)."""
    lo, hi = (np.asarray(b, float).reshape(-1) for b in system.domain)
    if getattr(system, "nu", 0):
        ulo, uhi = (np.asarray(b, float).reshape(-1) for b in system.input_domain)
        lo, hi = np.concatenate([lo, ulo]), np.concatenate([hi, uhi])
    return lo, hi


class FrozenInputView:
    """``ξ = (x, u) ↦ (f(x, u), 0)``, ``A(x, u)``, ``C(x, u)``, batched in torch.

    ``f`` returns the tangent of the frozen-input flow (length ``nx + nu``, the input part
    zero), so a directional derivative along it is ``L_f`` of the frozen system;
    ``A (..., nx, nx)`` and ``C (..., ny, nx)`` are the state Jacobians.

    Parameters
    ----------
    system : SymbolicSystem with ``nu > 0``
    """

    def __init__(self, system):
        self.system = system
        self._st = system.to_torch()
        self.nx = int(system.nx)
        self.n_in = self.nx + int(system.nu)
        self.domain = joint_domain(system)
        ulo, uhi = (np.asarray(b, float) for b in system.input_domain)
        self.u_centre = 0.5 * (ulo + uhi)

    def split(self, xi: Tensor) -> tuple[Tensor, Tensor]:
        return xi[..., :self.nx], xi[..., self.nx:]

    def f(self, xi: Tensor) -> Tensor:
        x, u = self.split(xi)
        return torch.cat([self._st.f(x, u), torch.zeros_like(u)], -1)

    def A(self, xi: Tensor) -> Tensor:
        return self._st.A(*self.split(xi))

    def C(self, xi: Tensor) -> Tensor:
        return self._st.C(*self.split(xi))

    def equilibria(self, Q, R, equilibria=None) -> list:
        """The detectable-equilibrium records of the system frozen at the centre ``u_c`` of
        ``input_domain``, as joint points ``(x_e, u_c)`` (``equilibria``: states of that frozen
        system, default its own)."""
        eqs = detectable_equilibria(self.system.frozen(self.u_centre), Q, R, equilibria)
        return [dataclasses.replace(e, x=np.concatenate([e.x, self.u_centre])) for e in eqs]


@dataclasses.dataclass
class _AutonomousView:
    """The same interface for an autonomous system (the exported modules themselves)."""

    system: object

    def __post_init__(self):
        st = self.system.to_torch()
        self.f, self.A, self.C = st.f, st.A, st.C
        self.n_in = int(self.system.nx)
        self.domain = joint_domain(self.system)

    def equilibria(self, Q, R, equilibria=None) -> list:
        return detectable_equilibria(self.system, Q, R, equilibria)


def stage1_view(system):
    """The system as stage 1 sees it: :class:`FrozenInputView` with inputs, else the
    exported modules (attributes ``f, A, C, n_in, domain, equilibria``)."""
    return FrozenInputView(system) if getattr(system, "nu", 0) else _AutonomousView(system)
