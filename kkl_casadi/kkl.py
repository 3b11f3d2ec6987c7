"""Stage 2: the locally optimal, contracting KKL observer (paper §5).

Learn ``T̂: ℝ^{nx} → ℝ^{nz}``, ``τ̂: ℝ^{nz} → ℝ^{nx}`` (scaled tanh MLPs) and latent dynamics
``φ̂(z, y)`` on ``ℓ_pde + ℓ_inv + ℓ_opt`` (eq:loss_L) with the stage-1 ``P̂⁻¹`` frozen. The
observer is ``ż = φ̂(z, y), x̂ = τ̂(z)`` (eq:KKL-observer).

Variants (names as in DESIGN.md's metrics):

========== ============== ======================================== ==========================
variant    observer name  latent dynamics                          loss
========== ============== ======================================== ==========================
opt        kkl_opt        NodeREN (contracting by construction)    ℓ_pde + ℓ_inv + ℓ_opt paper
opt_latent kkl_opt_latent NodeREN                                  … + ℓ_opt latent (full,
                                                                   + measurement gain)
contract   kkl_contract   NodeREN                                  ℓ_pde + ℓ_inv
heuristic  kkl_heuristic  fixed ż = Dz + Fy (Bessel/Butterworth)   ℓ_pde + ℓ_inv
========== ============== ======================================== ==========================

Measurement injection (default ``affine_injection=True``, chosen by numbers):
``benchmarks/bench_stage2.py injection`` (VdP, variant ``opt``, the quick preset as it was then,
1500 iterations, P̂⁻¹ = constant ARE solution at the origin as stage-1 proxy, Test M,
100 trajectories, RMSE over t ∈ [15, 30] s):

=================== ========== ==========
RMSE                dt = 0.01  dt = 0.001
=================== ========== ==========
affine (D₁₂ = 0)    0.184      0.153
through tanh (D₁₂)  0.303      0.277
EKF (same Q, R)     0.062      0.019
=================== ========== ==========

Entry points: :func:`train_observer`, :func:`load_observer`, :data:`PRESETS`,
:class:`KKLObserver`.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from . import _io
from .weights import check_weights, weight_matrix
from .errors import CheckpointError, ConfigError, DataError
from .integrate import rollout
from .kkl_losses import ScaledMLP, kkl_losses, psi_kkl, psi_latent, sample_ball
from .noderen import LinearLatent, NodeREN
from .observers import Observer

Tensor = torch.Tensor
log = logging.getLogger(__name__)

__all__ = [
    "PRESETS",
    "VARIANTS",
    "KKLModel",
    "KKLObserver",
    "build_model",
    "evaluate_losses",
    "load_observer",
    "train_observer",
]

CKPT_KIND = "kkl_observer"

VARIANTS = {
    "opt": {"name": "kkl_opt", "latent": "noderen", "l_opt": "paper"},
    "opt_latent": {"name": "kkl_opt_latent", "latent": "noderen", "l_opt": "latent"},
    "contract": {"name": "kkl_contract", "latent": "noderen", "l_opt": None},
    "heuristic": {"name": "kkl_heuristic", "latent": "linear", "l_opt": None},
}

_COMMON = {
    "nz": None,              # None -> 2 nx (the paper's benchmarks)
    "rate": 0.1,             # certified NodeREN contraction rate
    "eps": 1e-3,
    "affine_injection": True,  # measured better on Test M (module docstring)
    "poles": "bessel",       # heuristic variant: "bessel", "butterworth" or a list of poles
    "pole_scale": 1.0,
    "radius": 0.1,           # r of the ball B_r(T̂(x)) for ℓ_opt (and of δy, gain term)
    "w_gain": 10.0,          # weight of the measurement-gain term of the latent ℓ_opt
    "w_pde": 1.0, "w_inv": 1.0, "w_opt": 1.0,
    "lr_min_ratio": 0.05,    # cosine decay to lr * lr_min_ratio
    "warmup": 0.05,          # linear lr warm-up over this fraction of the iterations
    "init_scale": 0.5,
    "skip": True,            # linear skip path in T̂ and τ̂ (ScaledMLP)
    "grad_clip": 10.0,
}

#: Training presets. ``smoke``: seconds (tests); ``quick``: VdP, all four variants within a
#: few CPU minutes; ``paper``: the paper's N = 5·10⁴ points of the domain, ~10 CPU minutes per
#: variant with ℓ_opt on 2 cores.  Measured on VdP (R = 1, benchmarks/bench_pipeline.py, Test M
#: RMSE of kkl_opt_latent / kkl_opt, EKF 0.064), with the Adam-only stage 1 of that time: quick
#: with 1500 iterations 0.184 / 0.234, with 4000 0.091 / 0.166; paper (6000 iterations at batch
#: 512, paper stage 1) 0.068 / 0.106.  With the Adam + L-BFGS stage 1, quick: 0.097 / 0.148.
#: Paper, 6000 → 12000 iterations (LM stage 1, gain term; bench_pipeline.py, Test-M RMSE of
#: kkl_opt_latent / EKF): VdP 1.169 → 1.121, Duffing 1.283 → 1.081 — at 6000 iterations ℓ_pde
#: and ℓ_inv were still falling and their misfit was Duffing's bias.
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=256, n_val=128, iters=30, batch=64, lr=3e-3, hidden=16,
                  layers=2, nq=8, val_every=15, ckpt_every=15, dtype="float64"),
    "quick": dict(_COMMON, n_train=5000, n_val=1000, iters=4000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32"),
    "paper": dict(_COMMON, n_train=50000, n_val=5000, iters=12000, batch=512, lr=1e-3,
                  hidden=64, layers=3, nq=32, val_every=1000, ckpt_every=500,
                  dtype="float32"),
}

#: ``w_gain`` (weight of the measurement-gain term of the latent ℓ_opt,
#: :func:`~kkl_casadi.kkl_losses.kkl_losses`): 10 was the best of 1, 10, 30, 100 on VdP
#: (paper preset then with 6000 iterations, seed 0) in exploratory runs; larger values fit
#: ℓ_pde / ℓ_inv worse and Test W suffers.  Benchmark printouts at 6000 iterations: VdP Test-M
#: RMSE / EKF 1.238 without the term, 1.169 with it (``bench_pipeline.py``); Duffing, where the
#: gap was the bias of ℓ_pde / ℓ_inv and moved with the stage-2 seed, 1.178 / 1.740 (seeds 0 / 1)
#: without, 1.283 / 1.590 with (``bench_stage2.py gain``).
_ARCH_KEYS = ("nz", "nq", "hidden", "layers", "rate", "eps", "affine_injection", "poles",
              "pole_scale", "dtype", "init_scale", "skip")


def _dtype(name: str) -> torch.dtype:
    try:
        return {"float32": torch.float32, "float64": torch.float64}[name]
    except KeyError:
        raise ConfigError(f"dtype must be 'float32' or 'float64', got {name!r}") from None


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
    nz = int(cfg["nz"] or 2 * nx)
    if nz < nx:
        raise ConfigError(f"nz must be >= nx = {nx}, got {nz}")
    lo = torch.as_tensor(np.asarray(domain[0], float), dtype=dt)
    hi = torch.as_tensor(np.asarray(domain[1], float), dtype=dt)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    skip = bool(cfg.get("skip", False))  # checkpoints from before the option: no skip path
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
                      affine_injection=cfg["affine_injection"], init_scale=cfg["init_scale"],
                      generator=generator, dtype=dt)
    elif latent == "linear":
        phi = LinearLatent(nz, ny, poles=cfg["poles"], pole_scale=cfg["pole_scale"], dtype=dt)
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


# ---------------------------------------------------------------------------------------------
# training

def _resolve_cfg(preset: str, config: Mapping[str, Any] | None) -> dict:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = copy.deepcopy(PRESETS[preset])
    for k, v in (config or {}).items():
        if k not in cfg:
            raise ConfigError(f"unknown stage-2 option {k!r}; known: {sorted(cfg)}")
        cfg[k] = v
    for k in ("n_train", "n_val", "iters", "batch", "hidden", "layers", "nq"):
        if isinstance(cfg[k], bool) or not isinstance(cfg[k], (int, np.integer)) or cfg[k] < 1:
            raise ConfigError(f"{k} must be a positive integer, got {cfg[k]!r}")
    for k in ("lr", "radius", "rate", "eps"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] > 0):
            raise ConfigError(f"{k} must be a positive number, got {cfg[k]!r}")
    for k in ("w_pde", "w_inv", "w_opt", "w_gain", "warmup"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] >= 0):
            raise ConfigError(f"{k} must be a non-negative number, got {cfg[k]!r}")
    if not isinstance(cfg["poles"], str):
        p = np.asarray(cfg["poles"], dtype=complex).ravel()
        cfg["poles"] = [[float(a.real), float(a.imag)] for a in p]
    return cfg


def _poles_arg(poles):
    if isinstance(poles, str):
        return poles
    return [complex(a, b) for a, b in poles]


def _state_hash(mod: nn.Module) -> str:
    hsh = hashlib.sha256()
    for k, v in sorted(mod.state_dict().items()):
        hsh.update(k.encode())
        hsh.update(v.detach().cpu().to(torch.float64).numpy().tobytes())
    return hsh.hexdigest()[:16]


def _uniform(n: int, domain, gen: torch.Generator, dtype) -> Tensor:
    lo = torch.as_tensor(np.asarray(domain[0], float), dtype=torch.float64)
    hi = torch.as_tensor(np.asarray(domain[1], float), dtype=torch.float64)
    u = torch.rand(n, lo.numel(), generator=gen, dtype=torch.float64)
    return (lo + (hi - lo) * u).to(dtype)


class _Ctx:
    """Everything the loss needs, bound once."""

    def __init__(self, model: KKLModel, tsys, info_inv, R_inv: Tensor, l_opt, *,
                 w_gain: float = 1.0, radius: float = 0.1):
        self.model, self.tsys, self.info, self.R_inv, self.l_opt = model, tsys, info_inv, \
            R_inv, l_opt
        self.w_gain, self.radius = float(w_gain), float(radius)

    def losses(self, x: Tensor, e: Tensor, *, l_opt, diagnostics: bool = False):
        m = self.model
        mats = m.phi.matrices()
        apply, apply_jac, apply_jac_y = m.phi.apply, m.phi.apply_jac, m.phi.apply_jac_y
        s = self.tsys
        # φ̂ is differentiated once in the parameters here (∂φ̂/∂z in closed form), so the
        # neuron loop runs without autograd (implicit-function gradient, see ren_apply)
        return kkl_losses(m.T, m.tau, lambda z, y: apply(mats, z, y, implicit_grad=True),
                          s.f, s.h, s.A, s.C, self.info, self.R_inv, x, e, l_opt=l_opt,
                          with_diagnostics=diagnostics, w_gain=self.w_gain,
                          y_radius=self.radius,
                          phi_jac=lambda z, y: apply_jac(mats, z, y, implicit_grad=True),
                          phi_jac_y=lambda z, y: apply_jac_y(mats, z, y, implicit_grad=True))


def evaluate_losses(observer: KKLObserver, info_inv: nn.Module, R, x: Tensor, *,
                    radius: float = 0.1, seed: int = 0, chunk: int = 2048) -> dict[str, float]:
    """Validation metrics (DESIGN.md ``stage2`` block) of an observer on the points ``x``.

    Returns ``l_pde``, ``l_inv``, ``l_opt`` (the variant's own form, or the paper's for the
    variants trained without ℓ_opt), ``l_opt_paper``, ``l_opt_latent``, ``l_opt_rel`` =
    mean |(Ψ̂_opt − Ψ̂_KKL)(x − x̂)|² / mean |Ψ̂_opt (x − x̂)|², ``l_gain`` (the gain term of
    the latent ℓ_opt, unweighted), ``gain_rel`` = mean ‖∂τ̂/∂z ∂φ̂/∂y − P̂⁻¹CᵀR⁻¹‖_F² /
    mean ‖P̂⁻¹CᵀR⁻¹‖_F² (the measurement-gain mismatch) and ``contraction_rate``.
    """
    sysm = observer.system
    if sysm is None:
        raise ConfigError("evaluate_losses needs observer.system")
    tsys = sysm.to_torch()
    d = observer.dtype
    R_inv = torch.as_tensor(np.linalg.inv(weight_matrix(R, sysm.ny, "R", definite=True)), dtype=d)
    w_gain = float(observer.meta.get("config", {}).get("w_gain", 0.0))  # older: no gain term
    ctx = _Ctx(observer.model, tsys, _Cast(info_inv), R_inv, None, w_gain=w_gain,
               radius=radius)
    gen = torch.Generator().manual_seed(int(seed) + 7919)
    e_all = sample_ball(x.shape[0], observer.nz, radius, gen).to(d)
    sums: dict[str, float] = {}
    n = 0
    for i in range(0, x.shape[0], chunk):
        xb = x[i:i + chunk].to(d)
        with torch.enable_grad():  # torch.func needs autograd on; nothing is kept
            out = ctx.losses(xb, e_all[i:i + chunk], l_opt=None, diagnostics=True)
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) * xb.shape[0]
        n += xb.shape[0]
    res = {k: v / n for k, v in sums.items()}
    variant_lopt = observer.meta.get("l_opt") or "paper"
    metrics = {
        "l_pde": res["l_pde"], "l_inv": res["l_inv"],
        "l_opt": res["l_opt_latent"] if variant_lopt == "latent" else res["l_opt_paper"],
        "l_opt_rel": res["opt_num"] / res["opt_den"] if res["opt_den"] > 0 else float("nan"),
        "l_opt_paper": res["l_opt_paper"], "l_opt_latent": res["l_opt_latent"],
        "l_gain": res["l_gain"],
        "gain_rel": res["gain_num"] / res["gain_den"] if res["gain_den"] > 0 else float("nan"),
        "contraction_rate": float(observer.certificate()[1]),
    }
    return metrics


def _meta_for(system, Q, R, variant, preset, seed, cfg, info_hash):
    arch = {k: cfg[k] for k in _ARCH_KEYS}
    arch["nz"] = int(cfg["nz"] or 2 * system.nx)
    arch["latent"] = VARIANTS[variant]["latent"]
    return {"system": system.name, "fingerprint": system.fingerprint, "nx": system.nx,
            "ny": system.ny, "domain": [list(map(float, system.domain[0])),
                                        list(map(float, system.domain[1]))],
            "Q": Q.tolist(), "R": R.tolist(), "variant": variant,
            "name": VARIANTS[variant]["name"], "l_opt": VARIANTS[variant]["l_opt"],
            "preset": preset, "seed": int(seed), "config": cfg, "architecture": arch,
            "info_inv_hash": info_hash}


def _model_from_meta(meta: dict, generator=None) -> KKLModel:
    arch = dict(meta["architecture"])
    cfg = dict(meta["config"], nz=arch["nz"])
    cfg["poles"] = _poles_arg(cfg["poles"])
    gen = generator or torch.Generator().manual_seed(0)
    return build_model(meta["nx"], meta["ny"], meta["domain"], cfg, arch["latent"], gen)


def train_observer(system, info_inv: nn.Module, Q, R, *, variant: str, preset: str = "quick",
                   seed: int = 0, out=None, device: str = "cpu", progress: bool = True,
                   resume: bool = True, config: Mapping[str, Any] | None = None):
    """Train a stage-2 KKL observer (eq:loss_L) with the frozen stage-1 ``P̂⁻¹``.

    Parameters
    ----------
    system : SymbolicSystem
    info_inv : nn.Module
        ``x (..., nx) -> P̂⁻¹(x) (..., nx, nx)``, frozen (its parameters are not trained).
    Q, R : scalar, diagonal or matrix
        Process / measurement weights (R enters Ψ̂_opt = P̂⁻¹CᵀR⁻¹C; both are recorded).
    variant : {"opt", "opt_latent", "contract", "heuristic"}
    preset : {"smoke", "quick", "paper"}
    seed : int
        Seeds the dataset, the initialisation and every minibatch / ball sample (the draw of
        iteration k depends on (seed, k) only, so a resumed run reproduces an uninterrupted
        one).
    out : path-like, optional
        Directory for ``observer_<variant>.pt`` (kind ``"kkl_observer"``, atomic, resumable)
        and ``stage2_<variant>.json``.
    device : str
    progress : bool
        tqdm progress bar.
    resume : bool
        Continue from (or return) an existing checkpoint with matching metadata.
    config : mapping, optional
        Overrides of the preset entries (e.g. ``{"nz": 4, "rate": 0.05, "iters": 500}``).

    Returns
    -------
    observer : KKLObserver
    metrics : dict
        The DESIGN.md ``stage2`` block (``l_pde``, ``l_inv``, ``l_opt``, ``l_opt_rel``,
        ``contraction_rate``, ``train_seconds``) on a validation set, plus ``l_opt_paper``,
        ``l_opt_latent``, ``variant``, ``name``, ``iters``.
    """
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; choose from {sorted(VARIANTS)}")
    if not isinstance(info_inv, nn.Module):
        raise ConfigError("info_inv must be an nn.Module x (..., nx) -> P̂⁻¹ (..., nx, nx)")
    cfg = _resolve_cfg(preset, config)
    Qm, Rm = check_weights(Q, R, system.nx, system.ny)
    spec = VARIANTS[variant]
    dt = _dtype(cfg["dtype"])
    dev = torch.device(device)
    info = copy.deepcopy(info_inv).to(dev)
    for p in info.parameters():
        p.requires_grad_(False)
    info.eval()
    info_hash = _state_hash(info)
    meta = _meta_for(system, Qm, Rm, variant, preset, seed, cfg, info_hash)
    tsys = system.to_torch()

    # data (float64 draw, then cast: same points whatever the dtype)
    gdata = torch.Generator().manual_seed(int(seed))
    x_train = _uniform(cfg["n_train"], system.domain, gdata, dt).to(dev)
    x_val = _uniform(cfg["n_val"], system.domain, gdata, dt).to(dev)
    if not torch.isfinite(x_train).all():
        raise DataError("non-finite training points; check the domain")
    ginit = torch.Generator().manual_seed(int(seed) + 1)
    cfg_b = dict(cfg, poles=_poles_arg(cfg["poles"]))
    model = build_model(system.nx, system.ny, system.domain, cfg_b, spec["latent"], ginit,
                        x_ref=x_train.cpu()).to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg["lr"])
    start, elapsed, history = 0, 0.0, []

    ckpt = json_path = None
    if out is not None:
        out = Path(out)
        ckpt = out / f"observer_{variant}.pt"
        json_path = out / f"stage2_{variant}.json"
    expect = {k: meta[k] for k in ("fingerprint", "Q", "R", "variant", "preset", "seed",
                                   "config", "info_inv_hash")}
    if ckpt is not None and resume and ckpt.is_file():
        m_old, st = _io.load_checkpoint(ckpt, CKPT_KIND, expect=expect, map_location=dev)
        model.load_state_dict(st["model"])
        start, elapsed = int(st["iteration"]), float(st["train_seconds"])
        history = list(m_old.get("history", []))
        if st.get("optimizer"):
            opt.load_state_dict(st["optimizer"])
        log.info("stage 2 %s: resuming from %s at iteration %d", variant, ckpt, start)

    obs = KKLObserver(model, spec["name"], system=system, meta=meta)
    R_inv = torch.as_tensor(np.linalg.inv(Rm), dtype=dt, device=dev)
    ctx = _Ctx(model, tsys, _Cast(info), R_inv, spec["l_opt"], w_gain=cfg["w_gain"],
               radius=cfg["radius"])
    nz = obs.nz
    iters = cfg["iters"]

    def save(it: int, final: bool, secs: float):
        if ckpt is None:
            return
        m = dict(meta, history=history, done=final)
        state = {"model": model.state_dict(), "iteration": it, "train_seconds": secs,
                 "optimizer": opt.state_dict()}
        _io.save_checkpoint(ckpt, CKPT_KIND, m, state)

    bar = None
    if progress and start < iters:
        from tqdm.auto import tqdm
        bar = tqdm(total=iters, initial=start, desc=f"stage2 {variant}", leave=False)
    model.train()
    t0 = time.perf_counter()
    for it in range(start, iters):
        g = torch.Generator().manual_seed(int(seed) * 1_000_003 + it)
        idx = torch.randint(0, x_train.shape[0], (cfg["batch"],), generator=g)
        xb = x_train[idx.to(dev)]
        e = sample_ball(cfg["batch"], nz, cfg["radius"], g).to(dt).to(dev)
        lr = cfg["lr"] * (cfg["lr_min_ratio"] + (1 - cfg["lr_min_ratio"])
                          * 0.5 * (1 + math.cos(math.pi * it / iters)))
        n_warm = int(cfg["warmup"] * iters)
        if it < n_warm:
            lr *= (it + 1) / n_warm
        for grp in opt.param_groups:
            grp["lr"] = lr
        ls = ctx.losses(xb, e, l_opt=spec["l_opt"] if cfg["w_opt"] > 0 else None)
        loss = cfg["w_pde"] * ls["l_pde"] + cfg["w_inv"] * ls["l_inv"]
        if "l_opt" in ls:
            loss = loss + cfg["w_opt"] * ls["l_opt"]
        if not torch.isfinite(loss):
            raise DataError(f"stage 2 {variant}: non-finite loss at iteration {it}; lower lr "
                            "or check P̂⁻¹ / the system on the domain")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg["grad_clip"]:
            torch.nn.utils.clip_grad_norm_(params, cfg["grad_clip"])
        opt.step()
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss):.3e}")
        done = it + 1
        if done % cfg["val_every"] == 0 or done == iters:
            vm = evaluate_losses(obs, info, Rm, x_val, radius=cfg["radius"], seed=seed)
            history.append({"iteration": done, **{k: vm[k] for k in
                                                  ("l_pde", "l_inv", "l_opt", "l_opt_rel")}})
            log.info("stage 2 %s it %d: %s", variant, done, history[-1])
        if ckpt is not None and (done % cfg["ckpt_every"] == 0 or done == iters):
            save(done, False, elapsed + time.perf_counter() - t0)
    if bar is not None:
        bar.close()
    elapsed = elapsed + (time.perf_counter() - t0 if start < iters else 0.0)
    model.eval()
    metrics = evaluate_losses(obs, info, Rm, x_val, radius=cfg["radius"], seed=seed)
    metrics.update(train_seconds=elapsed, variant=variant, name=spec["name"], iters=iters,
                   preset=preset)
    if ckpt is not None:
        save(iters, True, elapsed)
        _io.atomic_write_json(json_path, metrics)
    return obs, metrics


def load_observer(path, system=None, *, variant: str | None = None) -> KKLObserver:
    """Reload an observer saved by :func:`train_observer`.

    Parameters
    ----------
    path : path-like
        ``observer_<variant>.pt``, or the output directory together with ``variant``.
    system : SymbolicSystem, optional
        If given, the checkpoint must have been trained on it (fingerprint); it is attached to
        the observer (needed for Ψ̂_KKL).
    """
    p = Path(path)
    if p.is_dir():
        if variant is None:
            found = sorted(p.glob("observer_*.pt"))
            raise CheckpointError(f"{p} is a directory; pass variant= (found "
                                  f"{[f.name for f in found]})")
        p = p / f"observer_{variant}.pt"
    expect = {"fingerprint": system.fingerprint} if system is not None else None
    meta, st = _io.load_checkpoint(p, CKPT_KIND, expect=expect)
    if variant is not None and meta.get("variant") != variant:
        raise CheckpointError(f"{p} holds variant {meta.get('variant')!r}, not {variant!r}")
    if not meta.get("done", False):
        log.warning("%s is an unfinished training checkpoint", p)
    model = _model_from_meta(meta)
    try:
        model.load_state_dict(st["model"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{p}: weights do not fit the recorded architecture: {exc}") \
            from exc
    model.eval()
    return KKLObserver(model, meta["name"], system=system, meta=meta)
