"""The KKL observer ``ż = φ̂(z, y)``, ``x̂ = τ̂(z)`` (eq:KKL-observer): model and observer.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError
from ..evaluation.inputs import check_input
from ..integrate import rollout_sampled
from ..seeding import no_global_rng
from ..observer import Observer, not_a_tensor, sample_steps
from .losses import psi_kkl, psi_latent
from .maps import ScaledMLP
from .noderen import LinearLatent, NodeREN
from ..options import default_nz, torch_dtype

Tensor = torch.Tensor


class KKLModel(nn.Module):
    """Container of the three learned pieces: ``T`` (T̂), ``tau`` (τ̂), ``phi`` (φ̂).

    With known inputs (``input_domain`` given) φ̂ is driven by ``v = (y, ū)``, the input
    scaled to ``ū = (u − c)/r ∈ [−1, 1]`` by the centre and half-widths of ``input_domain``
    (saved buffers): ``ż = φ̂(z, y, u)`` (:meth:`latent_input`).
    """

    def __init__(self, T: nn.Module, tau: nn.Module, phi: nn.Module, input_domain=None):
        super().__init__()
        self.T, self.tau, self.phi = T, tau, phi
        self.nu = 0
        if input_domain is not None:
            dt = _module_dtype(T)
            lo = torch.as_tensor(np.asarray(input_domain[0], float), dtype=dt).reshape(-1)
            hi = torch.as_tensor(np.asarray(input_domain[1], float), dtype=dt).reshape(-1)
            self.nu = int(lo.numel())
            self.register_buffer("u_centre", 0.5 * (lo + hi))
            self.register_buffer("u_scale", 0.5 * (hi - lo))

    def latent_input(self, y: Tensor, u: Tensor | None) -> Tensor:
        """The input ``v`` of φ̂: ``y``, or ``(y, (u − c)/r)`` with known inputs."""
        if not self.nu:
            return y
        return torch.cat([y, (u.to(y) - self.u_centre.to(y)) / self.u_scale.to(y)], -1)


def latent_rollout(model, y: Tensor, u: Tensor | None, z0: Tensor, dt, *,
                   implicit_grad: bool = False) -> Tensor:
    """The latent trajectory ``(B, N, nz)`` of ``model`` from ``z0`` through ``y (B, N, ny)``
    (and the known input ``u``, held over each step while y is interpolated): the scheme of
    :meth:`KKLObserver.simulate_latent`.  ``implicit_grad``: see
    :func:`~.noderen.ren_apply` (exact first derivatives through the rollout)."""
    phi = model.phi
    mats = phi.matrices()

    def fun(z, v):
        return phi.apply(mats, z, v, implicit_grad=implicit_grad)

    v = model.latent_input(y, u)
    if u is None:
        return rollout_sampled(fun, z0, v, dt)
    # the end of step k: y_{k+1} with u_k still held
    v_end = model.latent_input(torch.cat([y[:, 1:], y[:, -1:]], 1), u)
    return rollout_sampled(fun, z0, v, dt, v_end=v_end)


def build_model(nx: int, ny: int, domain, cfg: Mapping[str, Any], latent: str,
                generator: torch.Generator, x_ref: Tensor | None = None,
                input_domain=None) -> KKLModel:
    """Build T̂, τ̂ (scaled MLPs) and φ̂ (NodeREN or fixed linear) from a configuration.

    T̂'s input is scaled by the domain; τ̂'s output is rescaled to the domain and its input
    standardised with the statistics of ``T̂(x_ref)`` at initialisation (``x_ref``: training
    points; the scalings are saved buffers, so a reloaded model is identical).  With an
    ``input_domain`` (known inputs) φ̂ takes ``(y, u)``: a NodeREN with ``ny + nu`` inputs, or
    the fixed linear ``Dz + Fy`` with zero columns for u.
    """
    nu = 0 if input_domain is None else int(np.asarray(input_domain[0]).size)
    dt = torch_dtype(cfg["dtype"])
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
            phi = NodeREN(nz, ny + nu, cfg["nq"], rate=cfg["rate"], eps=cfg["eps"],
                          affine_injection=cfg["affine_injection"],
                          init_scale=cfg["init_scale"], generator=generator, dtype=dt)
        elif latent == "linear":
            phi = LinearLatent(nz, ny, poles=cfg["poles"], pole_scale=cfg["pole_scale"],
                               dtype=dt, nu=nu)
        else:
            raise ConfigError(f"unknown latent dynamics {latent!r}")
    return KKLModel(T, tau, phi, input_domain=input_domain)


def _module_dtype(m: nn.Module) -> torch.dtype | None:
    for t in list(m.parameters()) + list(m.buffers()):
        if t.is_floating_point():
            return t.dtype
    return None


class Cast(nn.Module):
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
        self.nu = model.nu
        self.ny = model.phi.ny - model.nu

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the model (NumPy arguments of :meth:`simulate` are converted to it)."""
        return _module_dtype(self.model)

    @property
    def device(self) -> torch.device:
        """Where the model lives (NumPy arguments of :meth:`simulate` are put there)."""
        p = next(iter(self.model.parameters()), None)
        return p.device if p is not None else torch.device("cpu")

    def _input_spec(self):
        """What :func:`check_input` needs: the attached system, else the model's own record
        (``nu`` and the training box U from its input scaling)."""
        if self.system is not None:
            return self.system
        m = self.model
        box = None
        if self.nu:
            c, r = m.u_centre.detach().cpu().double(), m.u_scale.detach().cpu().double()
            box = ((c - r).numpy(), (c + r).numpy())
        return SimpleNamespace(name=self.name, nu=self.nu, input_domain=box)

    def _check(self, y: Tensor, s0: Tensor, n: int, what: str, u: Tensor | None = None):
        who = f"{self.name}.simulate"
        if not isinstance(y, Tensor):
            raise not_a_tensor(who, "y", y, f"(B, N, {self.ny})")
        if not isinstance(s0, Tensor):
            raise not_a_tensor(who, what, s0, f"(B, {n})")
        if self.nu and u is not None and not isinstance(u, Tensor):
            raise not_a_tensor(who, "u", u, f"(B, N, {self.nu})")
        if y.ndim != 3 or y.shape[-1] != self.ny or y.shape[1] < 1:
            raise DataError(f"y must be a tensor (B, N >= 1, {self.ny}), got {tuple(y.shape)}")
        check_input(self._input_spec(), u, y.shape[0], y.shape[1])  # also: u_k inside U
        if s0.ndim != 2 or s0.shape != (y.shape[0], n):
            raise DataError(f"{what} must be a tensor ({y.shape[0]}, {n}), got "
                            f"{getattr(s0, 'shape', type(s0))}")
        if not (torch.isfinite(y).all() and torch.isfinite(s0).all()):
            raise DataError(f"y and {what} must be finite")

    def simulate_latent(self, y: Tensor, z0: Tensor, dt: float, *, grad: bool = False,
                        u: Tensor | None = None) -> Tensor:
        """Latent trajectory ``(B, N, nz)`` at the N sample times of ``y (B, N, ny)`` from
        ``z0 (B, nz)`` at t_0: RK4 on [t_k, t_{k+1}] with y linear from y_k to y_{k+1} (the
        known input u_k held), the causal scheme of docs/design.md.  ``dt`` is the sample
        period or the N − 1 step lengths (:func:`~kkl_casadi.observer.sample_steps`)."""
        self._check(y, z0, self.nz, "z0", u)
        dt = sample_steps(dt, y.shape[1], who=f"{self.name}.simulate")
        d = self.dtype
        with torch.set_grad_enabled(grad):
            return latent_rollout(self.model, y.to(d), None if u is None else u.to(d),
                                  z0.to(d), dt)

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, *, grad: bool = False,
                 u: Tensor | None = None) -> Tensor:
        """Estimates ``(B, N, nx)`` at the sample times of ``y (B, N, ny)`` from the guess
        ``x̂₀ (B, nx)`` at t_0 (``z_0 = T̂(x̂₀)``; and the known input ``u (B, N, nu)`` of a
        system with inputs, u_k held over [t_k, t_{k+1}]).

        Tensors, or NumPy arrays (converted to the model's dtype and device); the result is a
        tensor, in the dtype of a tensor ``y`` (of the model for a NumPy ``y``)."""
        self._check(y, xhat0, self.nx, "xhat0", u)
        with torch.set_grad_enabled(grad):
            z0 = self.model.T(xhat0.to(self.dtype))
            z = self.simulate_latent(y, z0, dt, grad=grad, u=u)
            return self.model.tau(z).to(y.dtype)

    def _sys(self):
        if self.system is None:
            raise ConfigError(f"{self.name}: Ψ̂_KKL needs the system (A, h); pass system= to "
                              "load_observer or to KKLObserver")
        return self.system.to_torch()

    def _phi_fns(self):
        """φ̂, ``(φ̂, ∂φ̂/∂z)`` and ``∂φ̂/∂y`` in closed form, the matrices built once."""
        mats, phi = self.model.phi.matrices(), self.model.phi
        return ((lambda z, y: phi.apply(mats, z, y)), (lambda z, y: phi.apply_jac(mats, z, y)),
                (lambda z, y: phi.apply_jac_y(mats, z, y)))

    def _bound(self, xhat: Tensor, u: Tensor | None):
        from .losses import bind_input
        if self.nu and u is None:
            raise DataError(f"{self.name} has known inputs: pass u (B, {self.nu})")
        xi = xhat.to(self.dtype)
        if self.nu:
            xi = torch.cat([xi, u.to(xi)], -1)
        return bind_input(xi, self.nx, self._sys(), lambda x: x, *self._phi_fns(),
                          latent_input=self.model.latent_input)

    def psi_latent(self, xhat: Tensor, u: Tensor | None = None) -> Tensor:
        """ψ̂(x̂) of Prop. 2, ``(B, nx, nz)`` (at the known input ``u (B, nu)``, if any)."""
        b = self._bound(xhat, u)
        return psi_latent(self.model.T, self.model.tau, b.phi, b.A, b.h, b.x,
                          phi_jac=b.phi_jac)

    def psi_kkl(self, xhat: Tensor, u: Tensor | None = None) -> Tensor:
        """Ψ̂_KKL(x̂) = −ψ̂(x̂) ∂T̂/∂x(x̂) (eq:kkl_local_dynamics_Psi), ``(B, nx, nx)``."""
        b = self._bound(xhat, u)
        return psi_kkl(self.model.T, self.model.tau, b.phi, b.A, b.h, b.x, phi_jac=b.phi_jac)

    def certificate(self) -> tuple[Tensor, float]:
        """``(P, rate)`` of the latent dynamics (NodeREN or fixed linear)."""
        return self.model.phi.certificate()
