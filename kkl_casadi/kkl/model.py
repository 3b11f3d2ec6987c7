"""The KKL observer ``ż = φ̂(z, y)``, ``x̂ = τ̂(z)`` (eq:KKL-observer): model and observer.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError
from ..integrate import rollout
from ..seeding import no_global_rng
from ..observer import Observer
from .losses import psi_kkl, psi_latent
from .maps import ScaledMLP
from .noderen import LinearLatent, NodeREN
from .presets import _dtype, default_nz

Tensor = torch.Tensor


class KKLModel(nn.Module):
    """Container of the three learned pieces: ``T`` (T̂), ``tau`` (τ̂), ``phi`` (φ̂)."""

    def __init__(self, T: nn.Module, tau: nn.Module, phi: nn.Module):
        super().__init__()
        self.T, self.tau, self.phi = T, tau, phi


def build_model(nx: int, ny: int, domain, cfg: Mapping[str, Any], latent: str,
                generator: torch.Generator, x_ref: Tensor | None = None) -> KKLModel:
    """Build T̂, τ̂ (scaled MLPs) and φ̂ (NodeREN or fixed linear) from a configuration.

    T̂'s input is scaled by the domain; τ̂'s output is rescaled to the domain and its input
    standardised with the statistics of ``T̂(x_ref)`` at initialisation (``x_ref``: training
    points; the scalings are saved buffers, so a reloaded model is identical).
    """
    dt = _dtype(cfg["dtype"])
    nz = int(cfg["nz"] or default_nz(nx, ny))
    if nz < nx:
        raise ConfigError(f"nz must be >= nx = {nx}, got {nz}")
    lo = torch.as_tensor(np.asarray(domain[0], float), dtype=dt)
    hi = torch.as_tensor(np.asarray(domain[1], float), dtype=dt)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    skip = bool(cfg.get("skip", False))  # checkpoints from before the option: no skip path
    with no_global_rng():  # every weight comes from `generator`
        T = ScaledMLP(nx, nz, cfg["hidden"], cfg["layers"], in_center=c, in_scale=r,
                      generator=generator, dtype=dt, skip=skip)
        if x_ref is not None:
            with torch.no_grad():
                zr = T(x_ref.to(dt))
                zc, zs = zr.mean(0), zr.std(0).clamp_min(1e-3)
        else:
            zc, zs = None, None
        tau = ScaledMLP(nz, nx, cfg["hidden"], cfg["layers"], in_center=zc, in_scale=zs,
                        out_center=c, out_scale=r, generator=generator, dtype=dt, skip=skip)
        if latent == "noderen":
            phi = NodeREN(nz, ny, cfg["nq"], rate=cfg["rate"], eps=cfg["eps"],
                          affine_injection=cfg["affine_injection"],
                          init_scale=cfg["init_scale"], generator=generator, dtype=dt)
        elif latent == "linear":
            phi = LinearLatent(nz, ny, poles=cfg["poles"], pole_scale=cfg["pole_scale"],
                               dtype=dt)
        else:
            raise ConfigError(f"unknown latent dynamics {latent!r}")
    return KKLModel(T, tau, phi)


def _module_dtype(m: nn.Module) -> torch.dtype | None:
    for t in list(m.parameters()) + list(m.buffers()):
        if t.is_floating_point():
            return t.dtype
    return None


class _Cast(nn.Module):
    """Call a module in its own dtype and cast the result back (frozen P̂⁻¹ of any dtype)."""

    def __init__(self, mod: nn.Module):
        super().__init__()
        self.mod = mod
        self.dt = _module_dtype(mod)

    def forward(self, x: Tensor) -> Tensor:
        if self.dt is None or self.dt == x.dtype:
            return self.mod(x)
        return self.mod(x.to(self.dt)).to(x.dtype)


class KKLObserver(Observer):
    """KKL observer ``ż = φ̂(z, y)``, ``x̂ = τ̂(z)``, ``z(0) = T̂(x̂₀)`` (eq:KKL-observer).

    Parameters
    ----------
    model : KKLModel
    name : str (``kkl_opt``, ``kkl_opt_latent``, ``kkl_contract``, ``kkl_heuristic``)
    system : SymbolicSystem, optional
        Needed for :meth:`psi_kkl` / :meth:`psi_latent` (they use ``A(x̂)``, ``h(x̂)``).
    meta : dict, optional
        The checkpoint metadata (variant, architecture, Q, R, ...).
    """

    def __init__(self, model: KKLModel, name: str, system=None, meta: dict | None = None):
        self.model = model
        self.name = name
        self.system = system
        self.meta = dict(meta or {})
        self.nx = model.tau.n_out
        self.nz = model.T.n_out
        self.ny = model.phi.ny

    @property
    def dtype(self) -> torch.dtype:
        return _module_dtype(self.model)

    def _fun(self):
        mats = self.model.phi.matrices()
        apply = self.model.phi.apply
        return lambda z, y: apply(mats, z, y)

    def _check(self, y: Tensor, s0: Tensor, n: int, what: str):
        if not isinstance(y, Tensor) or y.ndim != 3 or y.shape[-1] != self.ny:
            raise DataError(f"y must be a tensor (B, K, {self.ny}), got "
                            f"{getattr(y, 'shape', type(y))}")
        if not isinstance(s0, Tensor) or s0.ndim != 2 or s0.shape != (y.shape[0], n):
            raise DataError(f"{what} must be a tensor ({y.shape[0]}, {n}), got "
                            f"{getattr(s0, 'shape', type(s0))}")
        if not (torch.isfinite(y).all() and torch.isfinite(s0).all()):
            raise DataError(f"y and {what} must be finite")

    def simulate_latent(self, y: Tensor, z0: Tensor, dt: float, *, grad: bool = False) -> Tensor:
        """Latent trajectory ``(B, K+1, nz)`` from ``z0 (B, nz)``; RK4, y_k held on [t_k, t_k+1]."""
        self._check(y, z0, self.nz, "z0")
        dt = float(dt)
        if not dt > 0:
            raise DataError(f"dt must be > 0, got {dt}")
        d = self.dtype
        with torch.set_grad_enabled(grad):
            return rollout(self._fun(), z0.to(d), y.to(d), dt)

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, *, grad: bool = False) -> Tensor:
        """Estimates ``(B, K+1, nx)`` from measurements ``y (B, K, ny)`` and ``x̂₀ (B, nx)``."""
        self._check(y, xhat0, self.nx, "xhat0")
        with torch.set_grad_enabled(grad):
            z0 = self.model.T(xhat0.to(self.dtype))
            z = self.simulate_latent(y, z0, dt, grad=grad)
            return self.model.tau(z).to(y.dtype)

    def _sys(self):
        if self.system is None:
            raise ConfigError(f"{self.name}: Ψ̂_KKL needs the system (A, h); pass system= to "
                              "load_observer or to KKLObserver")
        return self.system.to_torch()

    def _phi_fns(self):
        mats = self.model.phi.matrices()
        apply, apply_jac = self.model.phi.apply, self.model.phi.apply_jac
        return (lambda z, y: apply(mats, z, y)), (lambda z, y: apply_jac(mats, z, y))

    def psi_latent(self, xhat: Tensor) -> Tensor:
        """ψ̂(x̂) of Prop. 2, ``(B, nx, nz)``."""
        s = self._sys()
        xhat = xhat.to(self.dtype)
        phi, phi_jac = self._phi_fns()
        return psi_latent(self.model.T, self.model.tau, phi, s.A, s.h, xhat, phi_jac=phi_jac)

    def psi_kkl(self, xhat: Tensor) -> Tensor:
        """Ψ̂_KKL(x̂) = −ψ̂(x̂) ∂T̂/∂x(x̂) (eq:kkl_local_dynamics_Psi), ``(B, nx, nx)``."""
        s = self._sys()
        xhat = xhat.to(self.dtype)
        phi, phi_jac = self._phi_fns()
        return psi_kkl(self.model.T, self.model.tau, phi, s.A, s.h, xhat, phi_jac=phi_jac)

    def certificate(self) -> tuple[Tensor, float]:
        """``(P, rate)`` of the latent dynamics (NodeREN or fixed linear)."""
        return self.model.phi.certificate()
