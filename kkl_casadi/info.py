"""Stage 1: learn the inverse information matrix ``P̂⁻¹(x; θ_P)`` from the inverse PDRE.

The locally optimal gain of the paper is ``Ψ_opt(x) = P(x)⁻¹ C(x)ᵀ R⁻¹ C(x)`` where ``P`` solves
eq:PDRE.  Multiplying eq:PDRE left and right by ``P⁻¹`` gives the residual eq:P_residual

.. math::  ϱ(x) = -L_f \\hat P^{-1} + \\hat P^{-1} A^T + A \\hat P^{-1}
                 - \\hat P^{-1} C^T R^{-1} C \\hat P^{-1} + Q ,

which stage 1 drives to zero in the mean-square sense over samples of the domain
(eq:dataset, eq:optimization_P).

Robust equilibrium handling.  The PDRE is hyperbolic; its characteristics are the trajectories
of ``f``.  Where all of them come out of an equilibrium (inside the Van der Pol limit cycle),
``P⁻¹`` is fixed by its value there, which a uniform least-squares residual pins down only
weakly.  At an equilibrium with a detectable linearization the PDRE reduces to the ARE, so this
module (i) initialises the network at the ARE solution ``S`` of the first such equilibrium
(:class:`InfoInvNet` is parametrised around a reference matrix) and pins it there exactly (hard
anchor), (ii) adds the penalty ``w_eq · ‖P̂⁻¹(x_eq) − S‖_F² / ‖S‖_F²`` for every detectable
equilibrium, (iii) adds a supervised term on values of ``Π = P⁻¹`` integrated along the
characteristics by a batched torch RK4 (:func:`riccati_targets`: from ``S`` where the backward
flow reaches the equilibrium, from inflow points of the domain boundary elsewhere, kept only
where the Riccati flow has measurably forgotten its start) and (iv) weights the residual per
sample by the size of its terms (``res_norm``) so that the large-|A| corners do not pull
``P̂⁻¹`` towards 0.  Non-detectable
equilibria (reverse Duffing at 0: the exact ``P⁻¹`` is unbounded there) get no ARE term; they
are reported with a note and with the behaviour of ``P̂⁻¹`` next to them.

Public API: :class:`InfoInvNet`, :func:`pdre_residual`, :func:`riccati_targets`,
:func:`train_info`, :func:`load_info_inv`, :func:`stage1_metrics`, :data:`PRESETS`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ._io import atomic_write_json, load_checkpoint, save_checkpoint
from .characteristics import check_weights, detectable_equilibria
from .errors import CheckpointError, ConfigError, DataError

log = logging.getLogger(__name__)
Tensor = torch.Tensor

__all__ = ["InfoInvNet", "pdre_residual", "riccati_targets", "train_info", "load_info_inv",
           "stage1_metrics", "PRESETS", "CHECKPOINT_NAME", "METRICS_NAME", "KIND"]

KIND = "info_inv"
CHECKPOINT_NAME = "info_inv.pt"
METRICS_NAME = "stage1.json"

#: Training presets.  ``n_train``/``n_val``: uniform samples of the domain (eq:dataset);
#: ``epochs``, ``batch``; cosine learning rate ``lr`` → ``lr_min`` over all iterations;
#: ``patience``: early stopping on the validation loss (epochs); ``eq_weight``: weight of the
#: ARE penalty at detectable equilibria; ``anchor``: hard constraint P̂⁻¹(x_eq) = S at the
#: first detectable equilibrium (see :class:`InfoInvNet`); ``ref_are``: parametrise around that
#: S; ``grow``: fraction of the iterations over which the sampled box grows from 10 % to 100 %
#: about the equilibrium (curriculum that follows the characteristics outward); ``hidden``:
#: MLP widths; ``dtype``: training dtype; ``grid``: points per axis for λ_min;
#: ``res_norm``: exponent p of the per-sample weight ``(1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ +
#: ‖L_f P̂⁻¹‖)/‖Q‖)^(−2p)`` (detached) on ‖ϱ‖² (0: plain mean square, 1: relative residual), so
#: that the large-|A| corners do not dominate; ``sup_weight``: weight of the supervised term
#: ``‖P̂⁻¹ − Π‖²/‖Π‖²`` on ``sup_n`` targets Π from :func:`riccati_targets` (``sup_T``,
#: ``sup_dt``, ``sup_tol`` its ``T``, ``dt``, ``tol``).  Measured on VdP (quick, R = 1, seed 0;
#: benchmarks/bench_stage1.py): without supervision the interior error against the
#: characteristics oracle was 18–22 %, with it 1–6 %.  Polish after Adam (in float64 whatever
#: ``dtype``) on the *plain* mean ‖ϱ‖²/‖Q‖² over the first ``polish_n`` training samples (the
#: reported metric, eq:optimization_P) + the ARE term + ``polish_sup`` × the supervised term,
#: validated and checkpointed every ``polish_chunk`` iterations; ``polish_iters`` iterations
#: (0: none) of ``polish_method``: ``"lbfgs"`` — full-batch L-BFGS function evaluations,
#: strong-Wolfe line search, ``polish_history`` curvature pairs; ``"lm"`` — Levenberg–Marquardt
#: steps (:mod:`kkl_casadi.least_squares`), each on ``lm_rows`` random polish samples and
#: ``lm_sup_rows`` random Riccati targets, damping from ``lm_mu``, the Gram matrix J Jᵀ formed in
#: ``lm_gram`` from the layer factors (:mod:`kkl_casadi.info_gram`).  Adam with the relative
#: weight finds the shape of the solution (interior, λ_min); the polish removes the residual
#: where |A| is large, which mini-batch Adam on the plain mean does not do without spoiling the
#: interior.  Gauss–Newton uses the least-squares structure that L-BFGS sees only through the
#: gradient: VdP R = 1, paper preset, residual 1.29e-3 with 80 LM steps of 1500 + 250 rows,
#: 1.66e-3 with 60 steps of 1000 + 500, 2.97e-3 with the earlier 3500 L-BFGS evaluations
#: (benchmarks/bench_stage1.py, README).  The steps on random subsets plateau at a noise floor
#: set by the subset size (more residual rows per step: lower floor).  A step has fewer rows
#: than weights, so it nearly interpolates its subset: drawn from only 5000 polish samples the
#: steps kept re-fitting the same points, and with ``polish_sup`` = 10 the supervised rows held
#: the residual back; the paper preset draws from 20 000 samples with ``polish_sup`` = 1
#: (VdP / Duffing R = 1: 1.29e-3 / 1.63e-3 before, 8.87e-4 / 9.71e-4 after; the interior
#: error stays below 1 %).
_COMMON = dict(lr=3e-3, lr_min=1e-5, eq_weight=10.0, anchor=True, ref_are=True, grow=0.0,
               dtype="float64", res_norm=1.0, sup_weight=1.0, sup_n=20_000, sup_T=20.0,
               sup_dt=0.02, sup_tol=1e-2, polish_iters=0, polish_n=10_000, polish_sup=10.0,
               polish_chunk=100, polish_history=50, polish_method="lbfgs", lm_mu=1e-3,
               lm_rows=1000, lm_sup_rows=500, lm_gram="float64")
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=1024, n_val=256, epochs=4, batch=256, lr_min=1e-4,
                  patience=50, hidden=(32, 32), grid=41, ckpt_every=1, sup_n=128, sup_T=8.0,
                  sup_dt=0.1, polish_iters=30, polish_n=512, polish_chunk=10),
    "quick": dict(_COMMON, n_train=50_000, n_val=10_000, epochs=150, batch=1000, patience=40,
                  hidden=(64, 64, 64), grid=201, ckpt_every=5, dtype="float32",
                  polish_iters=1000, polish_n=5000),
    "paper": dict(_COMMON, n_train=50_000, n_val=10_000, epochs=350, batch=1000, patience=80,
                  hidden=(64, 64, 64), grid=201, ckpt_every=5, dtype="float32",
                  polish_method="lm", polish_iters=80, polish_chunk=10, polish_n=20_000,
                  polish_sup=1.0, lm_rows=1500, lm_sup_rows=250, lm_gram="float32"),
}

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


# --------------------------------------------------------------------------------------------
# network
# --------------------------------------------------------------------------------------------
def _as_domain(domain, nx: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        lower, upper = (np.asarray(b, float).reshape(-1) for b in domain)
    except (TypeError, ValueError) as exc:
        raise DataError(f"domain must be a (lower, upper) pair, got {domain!r}") from exc
    if lower.shape != (nx,) or upper.shape != (nx,):
        raise DataError(f"domain bounds must have length {nx}, got {lower.shape}, {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(upper > lower)):
        raise DataError(f"domain must be finite with upper > lower, got {lower}, {upper}")
    return lower, upper


class InfoInvNet(nn.Module):
    """``x (..., nx) -> P̂⁻¹(x) (..., nx, nx)``, symmetric positive definite by construction.

    .. math::  \\hat P^{-1}(x) = M L(s) L(s)^T M^T + ε I, \\qquad s = (x - c) / w ,

    where ``c``, ``w`` are the centre and half-widths of the domain box, ``L(s)`` is lower
    triangular with the MLP's outputs below the diagonal and ``softplus(· + log(e − 1))`` on it
    (so a zero output gives ``L = I``), ``M`` is the Cholesky factor of a fixed SPD reference
    matrix (the ARE solution at an equilibrium, or ``I``) and ``ε > 0`` a floor.  For every
    input and every parameter value ``λ_min(P̂⁻¹) ≥ ε`` (``L`` has a positive diagonal, so the
    first term is positive definite too).

    Parameters
    ----------
    nx : int
        State dimension.
    domain : (lower, upper)
        The domain box; inputs are scaled to ``[-1, 1]^nx`` with it.
    hidden : sequence of int
        Hidden layer widths (tanh).
    eps : float, optional
        Eigenvalue floor; default ``1e-4 · λ_min(ref)``.
    ref : array_like (nx, nx), optional
        SPD reference matrix (default identity).
    anchor : array_like (nx,), optional
        Hard constraint: with an anchor ``x_a`` the MLP output is shifted by its value at
        ``x_a`` (``raw(s) − raw(s_a)``) and ``M = chol(ref − εI)``, so that
        ``P̂⁻¹(x_a) = ref`` exactly for every parameter value (used with ``ref = S`` at a
        detectable equilibrium, where eq:PDRE reduces to the ARE).
    """

    def __init__(self, nx: int, domain, hidden: Sequence[int] = (64, 64, 64),
                 eps: float | None = None, ref: Any = None, anchor: Any = None):
        super().__init__()
        if not isinstance(nx, (int, np.integer)) or nx < 1:
            raise ConfigError(f"nx must be a positive integer, got {nx!r}")
        nx = int(nx)
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ConfigError(f"hidden must be a non-empty sequence of positive widths: {hidden}")
        lower, upper = _as_domain(domain, nx)
        ref = np.eye(nx) if ref is None else np.asarray(ref, float)
        if ref.shape != (nx, nx) or not np.all(np.isfinite(ref)) or \
                np.max(np.abs(ref - ref.T)) > 1e-10 * max(1.0, np.abs(ref).max()):
            raise ConfigError(f"ref must be a finite symmetric {nx}x{nx} matrix")
        ref = 0.5 * (ref + ref.T)
        lam = np.linalg.eigvalsh(ref)
        if lam.min() <= 0:
            raise ConfigError(f"ref must be positive definite (eigenvalues {lam.tolist()})")
        if eps is None:
            eps = 1e-4 * float(lam.min())
        eps = float(eps)
        if not (eps > 0 and math.isfinite(eps)):
            raise ConfigError(f"eps must be a positive finite float, got {eps}")
        if anchor is not None:
            anchor = np.asarray(anchor, float).reshape(-1)
            if anchor.shape != (nx,) or not np.all(np.isfinite(anchor)):
                raise ConfigError(f"anchor must be a finite point of length {nx}, got {anchor}")
            if eps >= lam.min():
                raise ConfigError(f"eps={eps} must be below lambda_min(ref)={lam.min()} "
                                  "when an anchor is used")
            chol = np.linalg.cholesky(ref - eps * np.eye(nx))
        else:
            chol = np.linalg.cholesky(ref)
        self.nx, self.hidden, self.eps = nx, hidden, eps
        self._config = {"nx": nx, "domain": [lower.tolist(), upper.tolist()],
                        "hidden": list(hidden), "eps": eps, "ref": ref.tolist(),
                        "anchor": None if anchor is None else anchor.tolist()}
        m = nx * (nx + 1) // 2
        rows, cols = np.tril_indices(nx)
        E = torch.zeros(m, nx * nx, dtype=torch.float64)
        E[torch.arange(m), torch.as_tensor(rows * nx + cols)] = 1.0
        self.register_buffer("_scatter", E)
        self.register_buffer("_is_diag", torch.as_tensor(rows == cols))
        self.register_buffer("_centre", torch.as_tensor(0.5 * (lower + upper)))
        self.register_buffer("_half", torch.as_tensor(0.5 * (upper - lower)))
        self.register_buffer("_ref_chol", torch.as_tensor(chol))
        self._has_anchor = anchor is not None
        self.register_buffer("_anchor_s", torch.as_tensor(
            np.zeros(nx) if anchor is None else (anchor - 0.5 * (lower + upper))
            / (0.5 * (upper - lower))))
        self.register_buffer("_eye", torch.eye(nx, dtype=torch.float64))
        layers: list[nn.Module] = []
        width = nx
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        last = nn.Linear(width, m)
        self.mlp = nn.Sequential(*layers, last)
        self.double()
        self.reset_parameters()

    _SP_SHIFT = math.log(math.e - 1.0)  # softplus(0 + shift) = 1

    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """Xavier-uniform weights, zero biases, last layer scaled by 0.1 (P̂⁻¹ ≈ ref at init)."""
        with torch.no_grad():
            lin = [mod for mod in self.mlp if isinstance(mod, nn.Linear)]
            for i, mod in enumerate(lin):
                bound = math.sqrt(6.0 / (mod.in_features + mod.out_features))
                w = torch.rand(mod.weight.shape, generator=generator, dtype=torch.float64)
                mod.weight.copy_((2 * w - 1) * bound * (0.1 if i == len(lin) - 1 else 1.0))
                mod.bias.zero_()

    def config(self) -> dict:
        """Constructor arguments (JSON-able) to rebuild this network."""
        return copy.deepcopy(self._config)

    def restore_buffers(self) -> "InfoInvNet":
        """Recompute the constant buffers (scaling, ``M``, anchor) from :meth:`config` in the
        module's dtype: after a float32 → float64 round trip they would otherwise stay rounded
        to float32 (the VdP anchor was then off by 5.6e-8 relative, bench_stage1.py)."""
        fresh = InfoInvNet(**self._config)
        with torch.no_grad():
            for name, buf in fresh.named_buffers():
                mine = getattr(self, name)
                mine.copy_(buf.to(mine.dtype) if mine.is_floating_point() else buf)
        return self

    def cholesky_factor(self, x: Tensor) -> Tensor:
        """``M L(s)`` so that ``P̂⁻¹ = (M L)(M L)ᵀ + εI``; shape ``(..., nx, nx)``."""
        if not isinstance(x, Tensor):
            raise DataError(f"x must be a torch.Tensor, got {type(x).__name__}")
        if x.shape[-1:] != (self.nx,):
            raise DataError(f"x must have shape (..., {self.nx}), got {tuple(x.shape)}")
        dt = self._half.dtype  # the module's dtype (buffers follow .to(dtype))
        s = (x.to(dt) - self._centre) / self._half
        raw = self.mlp(s)
        if self._has_anchor:
            raw = raw - self.mlp(self._anchor_s)
        return self._factor_from_raw(raw)

    def _factor_from_raw(self, raw: Tensor) -> Tensor:
        vals = torch.where(self._is_diag, nn.functional.softplus(raw + self._SP_SHIFT), raw)
        L = (vals @ self._scatter).reshape(*raw.shape[:-1], self.nx, self.nx)
        return self._ref_chol @ L

    def from_raw(self, raw: Tensor) -> Tensor:
        """``P̂⁻¹`` from the (anchor-shifted) MLP output ``raw (..., nx(nx+1)/2)``; the head of
        :meth:`forward` (used by :mod:`kkl_casadi.info_gram`)."""
        ML = self._factor_from_raw(raw)
        return ML @ ML.transpose(-1, -2) + self.eps * self._eye

    def forward(self, x: Tensor) -> Tensor:
        ML = self.cholesky_factor(x)
        return ML @ ML.transpose(-1, -2) + self.eps * self._eye

    def jvp(self, x: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """``P̂⁻¹(x)`` and its directional derivative ``D P̂⁻¹(x)[v]`` (``L_f P̂⁻¹`` for ``v = f``).

        Forward mode: the tangent of the MLP is propagated by hand next to its value
        (``ż = W ȧ``, ``ȧ' = (1 − tanh²z) ż``), the head by :func:`torch.func.jvp`; equal to
        ``torch.func.jvp(self, (x,), (v,))`` (tests/test_info.py) and cheaper to train through
        (benchmarks/bench_lm_gram.py prints the ratio).  Used by :func:`pdre_residual`.
        """
        dt = self._half.dtype
        raw, rawd, _ = self.mlp_with_tangent(None, (x.to(dt) - self._centre) / self._half,
                                             v.to(dt) / self._half)
        return torch.func.jvp(self.from_raw, (raw,), (rawd,))

    def mlp_with_tangent(self, params, s, ds=None, probes=None):
        """The MLP at scaled inputs ``s`` with tangent ``ds`` (or None), anchor-shifted.

        ``params``: a dict of parameters to use instead of the module's (functional use);
        ``probes[j] = (e, ė, e_a)`` are added to the pre-activations ``z, ż, z_a`` (at ``s``,
        its tangent, the anchor) of linear layer ``j`` (see :mod:`kkl_casadi.info_gram`).
        Returns ``raw``, ``raw_dot`` (None without ``ds``) and the inputs ``(a, ȧ, a_a)`` of
        every linear layer.
        """
        lin = [m for m in self.mlp if isinstance(m, nn.Linear)]
        a, ad = s, ds
        aa = self._anchor_s if self._has_anchor else None
        inputs = []
        for j, i in enumerate(range(0, 2 * len(lin) - 1, 2)):
            if params is None:
                W, b = lin[j].weight, lin[j].bias
            else:
                W, b = params[f"mlp.{i}.weight"], params[f"mlp.{i}.bias"]
            inputs.append((a, ad, aa))
            z = a @ W.T + b
            zd = None if ad is None else ad @ W.T
            za = None if aa is None else aa @ W.T + b
            if probes is not None:
                e, ed, ea = probes[j]
                z = z + e
                zd = None if zd is None else zd + ed
                za = None if za is None else za + ea
            if j < len(lin) - 1:
                a = torch.tanh(z)
                ad = None if ad is None else (1 - a * a) * zd
                aa = None if aa is None else torch.tanh(za)
            else:
                a, ad, aa = z, zd, za
        return (a if aa is None else a - aa), ad, inputs


# --------------------------------------------------------------------------------------------
# residual
# --------------------------------------------------------------------------------------------
def _as_matrix(M: Any, n: int, like: Tensor, name: str) -> Tensor:
    if isinstance(M, Tensor):
        M = M.detach().to(dtype=like.dtype, device=like.device)
        if M.ndim == 0:
            M = M * torch.eye(n, dtype=like.dtype, device=like.device)
    else:
        arr = np.asarray(M, dtype=float)
        if arr.ndim == 0:
            arr = float(arr) * np.eye(n)
        M = torch.as_tensor(arr, dtype=like.dtype, device=like.device)
    if M.shape != (n, n):
        raise ConfigError(f"{name} must be a scalar or {n}x{n}, got shape {tuple(M.shape)}")
    return M


def pdre_terms(system_torch, x: Tensor, R: Any) -> tuple[Tensor, Tensor, Tensor]:
    """The state-only factors of eq:P_residual at ``x``: ``f(x)``, ``A(x)``,
    ``C(x)ᵀR⁻¹C(x)``; pass them as ``terms=`` to :func:`pdre_residual` to evaluate the residual
    on a fixed sample many times (the L-BFGS polish) without re-evaluating the model."""
    if not isinstance(x, Tensor):
        raise DataError(f"x must be a torch.Tensor, got {type(x).__name__}")
    if not torch.all(torch.isfinite(x)):
        raise DataError("x contains NaN or inf")
    fx, Ax, Cx = system_torch.f(x), system_torch.A(x), system_torch.C(x)
    nx = x.shape[-1]
    if fx.shape != x.shape or Ax.shape[-2:] != (nx, nx):
        raise DataError(f"system shapes do not match x {tuple(x.shape)}: f {tuple(fx.shape)}, "
                        f"A {tuple(Ax.shape)}")
    Rm = _as_matrix(R, Cx.shape[-2], x, "R")
    return fx, Ax, Cx.transpose(-1, -2) @ torch.linalg.solve(Rm, Cx)


def pdre_residual(info_inv, system_torch, x: Tensor, Q: Any, R: Any, *,
                  return_value: bool = False, terms: tuple | None = None):
    """Residual of the inverse PDRE, eq:P_residual, at states ``x``.

    .. math::  ϱ(x) = -L_f \\hat P^{-1}(x) + \\hat P^{-1} A(x)^T + A(x) \\hat P^{-1}
                     - \\hat P^{-1} C(x)^T R^{-1} C(x) \\hat P^{-1} + Q

    ``L_f P̂⁻¹(x) = d/dt P̂⁻¹(x + t f(x))|_{t=0}`` is one forward-mode directional derivative
    (``torch.func.jvp`` with tangent ``f(x)``; :meth:`InfoInvNet.jvp` for an InfoInvNet), never
    a full Jacobian or finite difference.

    Parameters
    ----------
    info_inv : callable
        ``x (..., nx) -> (..., nx, nx)``; must act pointwise over leading dimensions.
    system_torch : object
        With callables ``f`` ``(..., nx)->(..., nx)``, ``A`` ``(..., nx)->(..., nx, nx)``,
        ``C`` ``(..., nx)->(..., ny, nx)`` (``SymbolicSystem.to_torch()``).
    x : Tensor ``(..., nx)``
    Q : ``(nx, nx)`` or scalar;  R : ``(ny, ny)`` or scalar (not re-validated here: see
        :func:`kkl_casadi.characteristics.check_weights`).
    return_value : bool
        Also return ``P̂⁻¹(x)``.
    terms : tuple, optional
        ``pdre_terms(system_torch, x, R)`` computed once for this ``x`` (then ``R`` is unused).

    Returns
    -------
    rho : Tensor ``(..., nx, nx)`` (and ``P̂⁻¹(x)`` if ``return_value``).
    """
    fx, Ax, CtRinvC = pdre_terms(system_torch, x, R) if terms is None else terms
    Qm = _as_matrix(Q, x.shape[-1], x, "Q")
    if isinstance(info_inv, InfoInvNet):
        Pi, LfPi = info_inv.jvp(x, fx)
    else:
        Pi, LfPi = torch.func.jvp(info_inv, (x,), (fx,))
    rho = pdre_rho(Pi, LfPi, Ax, CtRinvC, Qm)
    return (rho, Pi) if return_value else rho


def pdre_rho(Pi: Tensor, LfPi: Tensor, Ax: Tensor, CtRinvC: Tensor, Qm: Tensor) -> Tensor:
    """eq:P_residual from its parts: ``−L_f Π + ΠAᵀ + AΠ − ΠCᵀR⁻¹CΠ + Q``."""
    PiAt = Pi @ Ax.transpose(-1, -2)
    return -LfPi + PiAt + PiAt.transpose(-1, -2) - Pi @ CtRinvC @ Pi + Qm


def _riccati_rhs(system_torch, x: Tensor, Pi: Tensor, Qm: Tensor, Rm: Tensor) -> Tensor:
    Ax, Cx = system_torch.A(x), system_torch.C(x)
    PiAt = Pi @ Ax.transpose(-1, -2)
    CtRinvC = Cx.transpose(-1, -2) @ torch.linalg.solve(Rm, Cx)
    return PiAt + PiAt.transpose(-1, -2) + Qm - Pi @ CtRinvC @ Pi


def riccati_targets(system_torch, x: Tensor, Q: Any, R: Any, *, domain,
                    equilibria: Sequence = (), pi0: Any = None, T: float = 20.0,
                    dt: float = 0.02, dx: float = 0.02, tol: float = 1e-2,
                    eq_radius: float = 1e-3) -> dict:
    """Supervision for stage 1: ``Π = P⁻¹`` along characteristics, batched torch RK4.

    Along every trajectory of ``f``, ``Π(t) = P⁻¹(x(t))`` obeys the forward Riccati ODE
    (eq:P_residual with ϱ = 0 read along ``f``)

    .. math::  \\dot Π = A(x) Π + Π A(x)^T + Q - Π C(x)^T R^{-1} C(x) Π .

    For every sample: (1) integrate ``ẋ = −f`` backward for up to ``T`` seconds, stopping where
    the trajectory would leave ``domain`` (an inflow point); (2) from the end point integrate
    ``(x, Π)`` forward for the same number of steps, starting from ``Π = S_e`` if the end point is
    within ``eq_radius`` (relative to the domain half-widths) of a detectable equilibrium ``x_e``
    with ARE solution ``S_e`` (then the value is exact), else from two starts ``pi0/2`` and
    ``2·pi0``.  The Riccati flow forgets its start exponentially and is monotone, so where the two
    runs agree to ``tol`` (relative Frobenius) the start has been forgotten (a measured burn-in)
    and their mean is kept; elsewhere (short history next to an inflow boundary, slow flow near a
    non-detectable equilibrium) the sample is marked invalid.  Both passes use the time change
    ``dt/ds = τ(x) = dt/(1 + dt·‖f(x)/w‖/dx)``
    (``w`` the domain half-widths), an exact reparametrisation that keeps each RK4 step below a
    fraction ``dx`` of the box where ``f`` is fast.  The forward pass ends where the discrete
    flow takes it (close to, not exactly at, the sample), and the pair is taken there.

    Parameters
    ----------
    system_torch : object with ``f``, ``A``, ``C`` (``SymbolicSystem.to_torch()``)
    x : Tensor ``(N, nx)``
        Samples (float64 recommended).
    Q, R : ``(nx, nx)``, ``(ny, ny)`` tensors or arrays (already validated).
    domain : (lower, upper)
    equilibria : sequence of ``(x_e, S_e)`` pairs
        Detectable equilibria and their ARE solutions.
    pi0 : ``(nx, nx)``, optional
        Start value on inflow points (default: the first ``S_e``, else ``I``).
    T : float
        Longest backward time (s).
    dt, dx : float
        Largest time step; largest step relative to the domain half-widths.
    tol : float
        Agreement required between the two starts.
    eq_radius : float
        Distance (relative to the half-widths) at which a backward end point counts as "at"
        the equilibrium.

    Returns
    -------
    dict with ``x`` ``(N, nx)`` (end points), ``Pi`` ``(N, nx, nx)``, ``valid`` ``(N,)`` bool
    (exact start at an equilibrium, or start forgotten, and inside the domain), ``spread``
    ``(N,)`` (relative gap between the two starts), ``elapsed`` ``(N,)`` backward time,
    ``from_eq`` ``(N,)`` bool.
    """
    if not (T > 0 and dt > 0 and dx > 0 and tol > 0 and eq_radius > 0):
        raise ConfigError("riccati_targets needs T, dt, dx, tol, eq_radius > 0")
    if not isinstance(x, Tensor) or x.ndim != 2:
        raise DataError("x must be a (N, nx) tensor")
    if not torch.all(torch.isfinite(x)):
        raise DataError("x contains NaN or inf")
    nx = x.shape[1]
    lower, upper = _as_domain(domain, nx)
    lo = torch.as_tensor(lower, dtype=x.dtype, device=x.device)
    hi = torch.as_tensor(upper, dtype=x.dtype, device=x.device)
    half = 0.5 * (hi - lo)
    Qm = _as_matrix(Q, nx, x, "Q")
    eqs = [(torch.as_tensor(np.asarray(e), dtype=x.dtype, device=x.device),
            torch.as_tensor(np.asarray(S), dtype=x.dtype, device=x.device))
           for e, S in equilibria]
    if pi0 is None:
        pi0 = eqs[0][1] if eqs else torch.eye(nx, dtype=x.dtype, device=x.device)
    pi0 = _as_matrix(pi0, nx, x, "pi0")
    f = system_torch.f
    Rm = _as_matrix(R, system_torch.C(x[:1]).shape[-2], x, "R")

    def tau(s):
        return dt / (1.0 + dt * torch.linalg.vector_norm(f(s) / half, dim=-1) / dx)

    def inside(s):
        return torch.all((s >= lo) & (s <= hi), dim=-1)

    def rk4(fun, y):
        k1 = fun(y)
        k2 = fun([a + 0.5 * b for a, b in zip(y, k1)])
        k3 = fun([a + 0.5 * b for a, b in zip(y, k2)])
        k4 = fun([a + b for a, b in zip(y, k3)])
        return [a + (b1 + 2 * b2 + 2 * b3 + b4) / 6
                for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4)]

    def back(y):
        s = y[0]
        ts = tau(s)
        return [-f(s) * ts[:, None], ts]

    def fwd(y):
        s, P = y
        ts = tau(s)
        rhs = _riccati_rhs(system_torch, s[:, None], P, Qm, Rm)  # two starts share the path
        return [f(s) * ts[:, None], rhs * ts[:, None, None, None]]

    K = int(math.ceil(T / dt))
    with torch.no_grad():
        s, t = x.clone(), torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        steps = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
        active = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        for _ in range(K):
            s_new, t_new = rk4(back, [s, t])
            upd = active & inside(s_new) & torch.all(torch.isfinite(s_new), -1)
            s = torch.where(upd[:, None], s_new, s)
            t = torch.where(upd, t_new, t)
            steps += upd.long()
            active = upd & (t < T)
            if not bool(active.any()):
                break
        P = torch.stack([0.5 * pi0, 2.0 * pi0]).expand(x.shape[0], 2, nx, nx).clone()
        from_eq = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for xe, Se in eqs:
            near = torch.linalg.vector_norm((s - xe) / half, dim=-1) <= eq_radius
            P = torch.where(near[:, None, None, None], Se, P)
            from_eq |= near
        n_max = int(steps.max()) if steps.numel() else 0
        for k in range(n_max):
            go = steps >= n_max - k
            s_new, P_new = rk4(fwd, [s, P])
            s = torch.where(go[:, None], s_new, s)
            P = torch.where(go[:, None, None, None], P_new, P)
        P = 0.5 * (P + P.transpose(-1, -2))
        spread = (torch.linalg.matrix_norm(P[:, 1] - P[:, 0])
                  / torch.linalg.matrix_norm(P[:, 1]).clamp_min(1e-300))
        P = 0.5 * (P[:, 0] + P[:, 1])
        ok = torch.all(torch.isfinite(P.reshape(P.shape[0], -1)), -1) & inside(s)
        valid = ok & (from_eq | (spread <= tol))
    return {"x": s, "Pi": P, "valid": valid, "spread": spread, "elapsed": t, "from_eq": from_eq}


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _grid(lower: np.ndarray, upper: np.ndarray, per_dim: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, per_dim) for lo, hi in zip(lower, upper)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(lower))


def _grid_size(nx: int, grid: int) -> int:
    # same total budget as grid**2 points in 2-D
    return max(3, int(round((grid ** 2) ** (1.0 / nx)))) if nx != 2 else grid


def _check_system_on(system_torch, x: Tensor, what: str) -> None:
    with torch.no_grad():
        for name in ("f", "A", "C"):
            val = getattr(system_torch, name)(x)
            if not torch.all(torch.isfinite(val)):
                bad = x[~torch.isfinite(val).reshape(x.shape[0], -1).all(-1)][:3]
                raise DataError(f"{name}(x) is not finite on {what} (e.g. at "
                                f"{bad.tolist()}): the domain must exclude singularities of the "
                                "model; shrink it")
            if val.abs().max() > 1e8:
                raise DataError(f"{name}(x) reaches {val.abs().max().item():.3g} on {what}: f "
                                "blows up in this domain; shrink it")


def _batched(fn, x: Tensor, chunk: int = 8192) -> Tensor:
    return torch.cat([fn(x[i:i + chunk]) for i in range(0, x.shape[0], chunk)])


def _eq_record(e) -> dict:
    return {"x": e.x.tolist(), "detectable": bool(e.detectable),
            "S": None if e.S is None else e.S.tolist(), "note": e.note}


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def stage1_metrics(model: nn.Module, system, Q: Any, R: Any, *, x_val: Tensor | None = None,
                   n_val: int = 10_000, grid: int = 201, seed: int = 0,
                   equilibria: Sequence | None = None) -> dict:
    """The DESIGN.md ``stage1`` block for a trained ``P̂⁻¹`` (float64 evaluation).

    Returns
    -------
    dict
        ``pdre_residual_mse`` = mean ``‖ϱ‖_F²`` (eq:P_residual) over ``x_val`` (default:
        ``n_val`` fresh uniform samples from ``seed``); ``pdre_residual_rel`` = that divided by
        ``‖Q‖_F²``; ``lambda_min_pinv``/``lambda_max_pinv`` over a ``grid``-per-axis grid of the
        domain; ``equilibrium`` (the first equilibrium, closest to the domain centre, or None),
        ``equilibrium_are_rel_err`` = ``‖P̂⁻¹(x_eq) − S‖_F/‖S‖_F`` or None with a reason in
        ``equilibrium_note``; ``equilibria`` (all, with per-equilibrium errors or, for
        non-detectable ones, ``P̂⁻¹(x_eq)``, its eigenvalues and the residual near it).
    """
    Qn, Rn = check_weights(Q, R, system.nx, system.ny)
    st = system.to_torch()
    model = copy.deepcopy(model).double().eval()
    lower, upper = _as_domain(system.domain, system.nx)
    lo, hi = torch.as_tensor(lower), torch.as_tensor(upper)
    if x_val is None:
        g = torch.Generator().manual_seed(int(seed) + 7919)
        x_val = lo + (hi - lo) * torch.rand(n_val, system.nx, generator=g, dtype=torch.float64)
    x_val = x_val.double()

    def res_sq(xb):
        return pdre_residual(model, st, xb, Qn, Rn).square().sum((-1, -2)).detach()

    with torch.no_grad():
        r2 = _batched(res_sq, x_val)
        xg = torch.as_tensor(_grid(lower, upper, _grid_size(system.nx, grid)))
        lam = _batched(lambda xb: torch.linalg.eigvalsh(model(xb)), xg)
    qn = float(np.sum(Qn ** 2))
    out: dict[str, Any] = {
        "pdre_residual_mse": float(r2.mean()),
        "pdre_residual_rel": float(r2.mean()) / qn if qn > 0 else None,
        "pdre_residual_max": float(r2.max()),
        "lambda_min_pinv": float(lam[:, 0].min()),
        "lambda_max_pinv": float(lam[:, -1].max()),
        "lambda_grid_points": int(xg.shape[0]),
        "n_val": int(x_val.shape[0]),
    }
    eqs = detectable_equilibria(system, Qn, Rn, equilibria)
    half = 0.5 * (upper - lower)
    recs = []
    for e in eqs:
        rec = _eq_record(e)
        with torch.no_grad():
            P0 = model(torch.as_tensor(e.x)).numpy()
        rec["pinv_at_eq"] = P0.tolist()
        rec["pinv_eigs_at_eq"] = np.linalg.eigvalsh(P0).tolist()
        if e.S is not None:
            rec["are_rel_err"] = float(np.linalg.norm(P0 - e.S) / np.linalg.norm(e.S))
        else:
            # report how P̂⁻¹ behaves next to a non-detectable equilibrium instead of fitting it:
            # its residual there against the floor no P̂⁻¹ can go below (f = 0 at x_eq)
            with torch.no_grad():
                r_eq = float(res_sq(torch.as_tensor(e.x)[None])[0])
            rec["residual_rel_at_eq"] = r_eq / qn if qn > 0 else None
            rec["are_residual_floor"] = e.extra.get("are_residual_floor")
            g = torch.Generator().manual_seed(int(seed) + 104729)
            for frac in (0.05, 0.2):
                xb = torch.as_tensor(e.x) + torch.as_tensor(frac * half) * (
                    2 * torch.rand(2000, system.nx, generator=g, dtype=torch.float64) - 1)
                with torch.no_grad():
                    rb = res_sq(xb)
                    lb = torch.linalg.eigvalsh(model(xb))
                rec[f"near_box_{frac}"] = {
                    "residual_mse": float(rb.mean()),
                    "lambda_max_pinv": float(lb[:, -1].max()),
                    "lambda_min_pinv": float(lb[:, 0].min())}
        recs.append(rec)
    out["equilibria"] = recs
    if recs:
        first = recs[0]
        out["equilibrium"] = first["x"]
        out["equilibrium_are_rel_err"] = first.get("are_rel_err")
        out["equilibrium_note"] = first["note"] or (
            "P_inv(x_eq) compared with the stabilizing ARE solution S of the linearization")
    else:
        out["equilibrium"] = None
        out["equilibrium_are_rel_err"] = None
        out["equilibrium_note"] = "no equilibrium of the model lies in the domain"
    return out


# --------------------------------------------------------------------------------------------
# training
# --------------------------------------------------------------------------------------------
def _resolve_preset(preset: str | Mapping, overrides: Mapping | None) -> dict:
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        cfg = dict(PRESETS[preset], name=preset)
    elif isinstance(preset, Mapping):
        cfg = dict(PRESETS["quick"], name="custom")
        cfg.update(preset)
    else:
        raise ConfigError(f"preset must be a name or a dict, got {preset!r}")
    for k, v in (overrides or {}).items():
        if k not in PRESETS["quick"]:
            raise ConfigError(f"unknown training option {k!r}; known: {sorted(PRESETS['quick'])}")
        cfg[k] = v
    for k in ("n_train", "n_val", "epochs", "batch", "grid", "ckpt_every"):
        if int(cfg[k]) < 1:
            raise ConfigError(f"{k} must be >= 1, got {cfg[k]}")
        cfg[k] = int(cfg[k])
    if cfg["dtype"] not in _DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg['dtype']!r}")
    if not (cfg["lr"] > 0 and cfg["lr_min"] >= 0 and cfg["eq_weight"] >= 0):
        raise ConfigError("lr must be > 0, lr_min and eq_weight >= 0")
    if not (cfg["res_norm"] >= 0 and cfg["sup_weight"] >= 0 and 0 <= cfg["grow"] <= 1):
        raise ConfigError("res_norm and sup_weight must be >= 0 and grow in [0, 1]")
    cfg["sup_n"] = int(cfg["sup_n"])
    if cfg["sup_weight"] > 0 and (cfg["sup_n"] < 1 or not (cfg["sup_T"] > 0 and cfg["sup_dt"] > 0
                                                           and cfg["sup_tol"] > 0)):
        raise ConfigError("with sup_weight > 0, sup_n must be >= 1 and sup_T, sup_dt, sup_tol > 0")
    for k in ("polish_iters", "polish_n", "polish_chunk", "polish_history"):
        if int(cfg[k]) != cfg[k] or int(cfg[k]) < (0 if k == "polish_iters" else 1):
            raise ConfigError(f"{k} must be an integer >= {0 if k == 'polish_iters' else 1}, "
                              f"got {cfg[k]!r}")
        cfg[k] = int(cfg[k])
    if cfg["polish_n"] > cfg["n_train"]:
        raise ConfigError(f"polish_n={cfg['polish_n']} exceeds n_train={cfg['n_train']}: the "
                          "polish runs on a subset of the training samples")
    if not cfg["polish_sup"] >= 0:
        raise ConfigError(f"polish_sup must be >= 0, got {cfg['polish_sup']!r}")
    if cfg["polish_method"] not in ("lbfgs", "lm"):
        raise ConfigError(f"polish_method must be 'lbfgs' or 'lm', got {cfg['polish_method']!r}")
    for k in ("lm_rows", "lm_sup_rows"):
        if int(cfg[k]) != cfg[k] or int(cfg[k]) < 1:
            raise ConfigError(f"{k} must be an integer >= 1, got {cfg[k]!r}")
        cfg[k] = int(cfg[k])
    if cfg["lm_gram"] not in _DTYPES:
        raise ConfigError(f"lm_gram must be one of {sorted(_DTYPES)}, got {cfg['lm_gram']!r}")
    if not (cfg["lm_mu"] > 0 and math.isfinite(cfg["lm_mu"])):
        raise ConfigError(f"lm_mu must be a positive finite float, got {cfg['lm_mu']!r}")
    cfg["hidden"] = [int(h) for h in cfg["hidden"]]
    return cfg


def _reference(eqs, system_torch, x: Tensor, Qn: np.ndarray, Rn: np.ndarray) -> np.ndarray:
    """SPD reference for the network: S of the first detectable equilibrium, else a scalar
    guess ``s·I`` from the scalar Riccati balance ``q = s² c²/r`` (``s = √(q/γ)``, γ the mean
    of ``‖CᵀR⁻¹C‖``)."""
    for e in eqs:
        if e.S is not None:
            return e.S
    with torch.no_grad():
        Cx = system_torch.C(x[:2048]).double()
        G = Cx.transpose(-1, -2) @ torch.linalg.solve(torch.as_tensor(Rn), Cx)
        gam = float(torch.linalg.matrix_norm(G, ord=2).mean())
    q = float(np.linalg.norm(Qn, 2))
    nx = Qn.shape[0]
    s = math.sqrt(q / gam) if (q > 0 and gam > 0) else 1.0
    return s * np.eye(nx)


def _meta(system, Qn, Rn, cfg, seed, net_cfg) -> dict:
    return {"system": getattr(system, "name", "?"),
            "fingerprint": str(getattr(system, "fingerprint", "")),
            "nx": int(system.nx), "ny": int(system.ny),
            "Q": Qn.tolist(), "R": Rn.tolist(), "architecture": net_cfg,
            "preset": cfg, "seed": int(seed)}


def train_info(system, Q: Any = 1.0, R: Any = 1.0, *, preset: str | Mapping = "quick",
               seed: int = 0, out: str | Path | None = None, device: str = "cpu",
               dtype: torch.dtype | str | None = None, progress: bool = True,
               resume: bool = True, equilibria: Sequence | None = None,
               overrides: Mapping | None = None, stop_after: int | None = None
               ) -> tuple[InfoInvNet, dict]:
    """Train ``P̂⁻¹(x; θ_P)`` by minimising eq:optimization_P (+ ARE and supervised terms).

    Loss per mini-batch ``B`` (``B_s`` a batch of Riccati targets, :func:`riccati_targets`):

    .. math::  \\frac{1}{|B| \\|Q\\|_F^2} \\sum_{x \\in B} ω(x)^{-2p} \\|ϱ(x)\\|_F^2
               + w_{eq} \\sum_{x_e} \\frac{\\|\\hat P^{-1}(x_e) - S_e\\|_F^2}{\\|S_e\\|_F^2}
               + \\frac{w_{sup}}{|B_s|} \\sum_{(x, Π) \\in B_s}
                 \\frac{\\|\\hat P^{-1}(x) - Π\\|_F^2}{\\|Π\\|_F^2}

    with the detached scale ``ω = 1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ + ‖L_f P̂⁻¹‖)/‖Q‖`` and
    ``p = res_norm``, over ``n_train`` uniform samples of ``system.domain`` (eq:dataset),
    Adam, cosine learning rate per iteration, early stopping on a fresh validation set (best
    weights kept); then, with ``polish_iters > 0``, a float64 polish of the same loss with
    ``p = 0`` and ``w_sup = polish_sup``: full-batch L-BFGS (``polish_method="lbfgs"``) or
    subsampled Levenberg–Marquardt steps (``"lm"``, the paper preset; :data:`PRESETS`).  Early
    stopping (and the choice of the best weights in the polish) uses the plain mean
    ``‖ϱ‖²/‖Q‖²`` (+ ARE term) on the validation set, the quantity reported as
    ``pdre_residual_rel``.

    Parameters
    ----------
    system : SymbolicSystem
    Q, R : weights (Q ⪰ 0, R ≻ 0; scalars mean multiples of I).
    preset : "smoke" | "quick" | "paper" | dict
        See :data:`PRESETS`; a dict updates "quick".
    seed : int
        Seeds data, initialisation and shuffling (same seed → same numbers on CPU).
    out : path, optional
        Directory for ``info_inv.pt`` (checkpoint, kind "info_inv") and ``stage1.json``.
    device : str
    dtype : torch dtype or "float32"/"float64", optional
        Training dtype (default: the preset's). Metrics are always computed in float64.
    progress : bool
        tqdm progress bar.
    resume : bool
        Continue from ``out/info_inv.pt`` if present (refused if made for another system,
        Q, R, preset or seed); ``False`` starts afresh and overwrites it.
    equilibria : sequence of points, optional
        Replaces ``system.equilibria()``.
    overrides : dict, optional
        Preset entries to change (e.g. ``{"epochs": 10}``).
    stop_after : int, optional
        Run at most this many units in this call (Adam epochs, then polish chunks of
        ``polish_chunk`` iterations), then checkpoint and return (resumable).

    Returns
    -------
    model : InfoInvNet (float64, eval mode, on CPU)
    metrics : dict
        :func:`stage1_metrics` plus ``train_seconds``, ``epochs_run``, ``best_epoch``,
        ``best_val_loss``, ``completed``, ``preset``, ``seed``, ``Q``, ``R``.

    Raises
    ------
    ConfigError, DataError, CheckpointError
    """
    from tqdm.auto import tqdm

    cfg = _resolve_preset(preset, overrides)
    if dtype is not None:
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ConfigError(f"dtype must be float32 or float64, got {dtype!r}")
            cfg["dtype"] = dtype
        elif dtype in (torch.float32, torch.float64):
            cfg["dtype"] = "float32" if dtype == torch.float32 else "float64"
        else:
            raise ConfigError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    tdt = _DTYPES[cfg["dtype"]]
    if not isinstance(seed, (int, np.integer)):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    nx, ny = int(system.nx), int(system.ny)
    Qn, Rn = check_weights(Q, R, nx, ny)
    lower, upper = _as_domain(system.domain, nx)
    st = system.to_torch()
    dev = torch.device(device)

    t_setup = time.perf_counter()
    # ---- data (eq:dataset), seeded; regenerated identically on resume
    g = torch.Generator().manual_seed(int(seed))
    lo, hi = torch.as_tensor(lower), torch.as_tensor(upper)
    x_tr = lo + (hi - lo) * torch.rand(cfg["n_train"], nx, generator=g, dtype=torch.float64)
    x_va = lo + (hi - lo) * torch.rand(cfg["n_val"], nx, generator=g, dtype=torch.float64)
    _check_system_on(st, x_tr, "the training samples")
    _check_system_on(st, torch.as_tensor(_grid(lower, upper, _grid_size(nx, 21))),
                     "a grid of the domain")

    eqs = detectable_equilibria(system, Qn, Rn, equilibria)
    for e in eqs:
        if e.S is None:
            log.warning("%s: %s", getattr(system, "name", "system"), e.note)
    fit = [e for e in eqs if e.S is not None]
    ref = _reference(eqs if cfg["ref_are"] else [], st, x_tr, Qn, Rn)

    torch.manual_seed(int(seed))
    anchor = fit[0].x if (cfg["anchor"] and fit) else None
    model = InfoInvNet(nx, (lower, upper), hidden=cfg["hidden"], ref=ref, anchor=anchor)
    model.reset_parameters(torch.Generator().manual_seed(int(seed) + 1))
    net_cfg = model.config()
    meta = _meta(system, Qn, Rn, cfg, seed, net_cfg)
    model = model.to(device=dev, dtype=tdt)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])

    n_it = math.ceil(cfg["n_train"] / cfg["batch"])
    total_it = cfg["epochs"] * n_it
    grow_it = int(cfg["grow"] * total_it)
    grow_c = (torch.as_tensor(fit[0].x, dtype=tdt, device=dev)
              if (fit and grow_it > 0) else None)
    state = {"epoch": 0, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0,
             "seconds": 0.0, "history": [], "completed": False, "adam_done": False,
             "polish_evals": 0, "polish_done": False, "polish_history": [], "lm_mu": None}
    lbfgs_state = None
    best_sd = copy.deepcopy(model.state_dict())

    ckpt = Path(out) / CHECKPOINT_NAME if out is not None else None
    if ckpt is not None and ckpt.exists() and resume:
        expect = {k: meta[k] for k in ("fingerprint", "system", "nx", "Q", "R", "architecture",
                                       "preset", "seed")}
        _, saved = load_checkpoint(ckpt, KIND, expect=expect)
        try:
            state.update(saved["train"]["state"])
            if state["adam_done"]:
                model.double()  # the polish runs in float64 (see _polish)
            model.load_state_dict(saved["train"]["model_current"])
            model.restore_buffers()
            opt.load_state_dict(saved["train"]["optimizer"])
            lbfgs_state = saved["train"].get("lbfgs")
            best_sd = saved["model"]
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{ckpt} cannot be resumed: {exc}") from exc
        log.info("resumed stage 1 from %s at epoch %d", ckpt, state["epoch"])

    qn = float(np.sum(Qn ** 2)) or 1.0
    sup_x = sup_P = sup_n2 = tg = keep = None

    def to_dtype(dt):
        # (re)bind every tensor the losses use to dtype dt, from the float64 sources
        nonlocal Qt, Rt, xe_t, Se_t, Se_n, x_tr_d, x_va_d, sup_x, sup_P, sup_n2
        Qt = torch.as_tensor(Qn, dtype=dt, device=dev)
        Rt = torch.as_tensor(Rn, dtype=dt, device=dev)
        xe_t = torch.as_tensor(np.stack([e.x for e in fit]) if fit else np.zeros((0, nx)),
                               dtype=dt, device=dev)
        Se_t = torch.as_tensor(np.stack([e.S for e in fit]) if fit else np.zeros((0, nx, nx)),
                               dtype=dt, device=dev)
        Se_n = Se_t.square().sum((-1, -2)) if fit else None
        x_tr_d, x_va_d = x_tr.to(dev, dt), x_va.to(dev, dt)
        if tg is not None and bool(keep.any()):
            sup_x = tg["x"][keep].to(dev, dt)
            sup_P = tg["Pi"][keep].to(dev, dt)
            sup_n2 = sup_P.square().sum((-1, -2))

    Qt = Rt = xe_t = Se_t = Se_n = x_tr_d = x_va_d = None
    # ---- supervision from Riccati integration along characteristics (riccati_targets)
    sup_info = {"n": 0, "valid": 0, "from_eq": 0}
    if cfg["sup_weight"] > 0:
        gs = torch.Generator().manual_seed(int(seed) + 31337)
        xs0 = lo + (hi - lo) * torch.rand(cfg["sup_n"], nx, generator=gs, dtype=torch.float64)
        tg = riccati_targets(st, xs0, Qn, Rn, domain=(lower, upper),
                             equilibria=[(e.x, e.S) for e in fit], pi0=ref, T=cfg["sup_T"],
                             dt=cfg["sup_dt"], tol=cfg["sup_tol"])
        keep = tg["valid"]
        sup_info = {"n": cfg["sup_n"], "valid": int(keep.sum()),
                    "from_eq": int((keep & tg["from_eq"]).sum())}
        log.info("stage 1: %d of %d Riccati targets valid (%d from an equilibrium)",
                 int(keep.sum()), cfg["sup_n"], int(tg["from_eq"].sum()))
    to_dtype(tdt)
    if sup_x is not None:
        sup_bs = max(1, math.ceil(sup_x.shape[0] / n_it))
    setup_seconds = time.perf_counter() - t_setup

    def res_loss(xb):
        r, Pi = pdre_residual(model, st, xb, Qt, Rt, return_value=True)
        r2 = r.square().sum((-1, -2))
        if cfg["res_norm"] > 0:
            # per-sample relative residual: divide by the size of the terms of ϱ (detached)
            with torch.no_grad():
                A_, C_ = st.A(xb), st.C(xb)
                PiAt = Pi @ A_.transpose(-1, -2)
                PiGPi = Pi @ C_.transpose(-1, -2) @ torch.linalg.solve(Rt, C_) @ Pi
                LfPi = PiAt + PiAt.transpose(-1, -2) - PiGPi + Qt - r
                fro = torch.linalg.matrix_norm
                scale = (1.0 + (2 * fro(PiAt) + fro(PiGPi) + fro(LfPi)) / math.sqrt(qn)) ** 2
            return (r2 / scale ** cfg["res_norm"]).mean() / qn
        return r2.mean() / qn

    def eq_loss():
        d = (model(xe_t) - Se_t).square().sum((-1, -2)) / Se_n
        return cfg["eq_weight"] * d.sum()

    def loss_fn(xb, it_in_ep, sperm):
        loss = res_loss(xb)
        if fit and cfg["eq_weight"] > 0:
            loss = loss + eq_loss()
        if sup_x is not None:
            idx = sperm[(it_in_ep * sup_bs) % sup_x.shape[0]:][:sup_bs]
            d = (model(sup_x[idx]) - sup_P[idx]).square().sum((-1, -2)) / sup_n2[idx]
            loss = loss + cfg["sup_weight"] * d.mean()
        return loss

    def polish_loss(x_po, terms):
        # eq:optimization_P as stated (plain mean ‖ϱ‖², no per-sample weight) on a fixed
        # sample, + the ARE term, + polish_sup × the supervised term on all Riccati targets
        r = pdre_residual(model, st, x_po, Qt, None, terms=terms)
        loss = r.square().sum((-1, -2)).mean() / qn
        if fit and cfg["eq_weight"] > 0:
            loss = loss + eq_loss()
        if sup_x is not None and cfg["polish_sup"] > 0:
            d = (model(sup_x) - sup_P).square().sum((-1, -2)) / sup_n2
            loss = loss + cfg["polish_sup"] * d.mean()
        return loss

    # Levenberg–Marquardt rows: the loss of polish_loss as a sum of squares — upper triangles
    # (off-diagonal entries × √2, so that ‖·‖² is the Frobenius norm²) of ϱ(x) on a random
    # subset of the polish sample, of P̂⁻¹ − Π on a subset of the Riccati targets, and of
    # P̂⁻¹(x_e) − S_e; the subsets of step k are drawn from (seed, k), so a resume is exact.
    # J Jᵀ is formed from the layer factors of the MLP (kkl_casadi.info_gram)
    iu = torch.triu_indices(nx, nx)
    iu_w = torch.where(iu[0] == iu[1], 1.0, math.sqrt(2.0)).to(torch.float64)

    def res_row(P, LfP, Ax, G):
        return pdre_rho(P, LfP, Ax, G, Qt)[iu[0], iu[1]] * iu_w

    def value_row(P, _, target, norm):
        return (P - target)[iu[0], iu[1]] * iu_w / norm

    def lm_rows(k, x_po, terms):
        from .info_gram import FactoredBlock, FactoredRows
        gk = torch.Generator().manual_seed(int(seed) * 1_000_033 + int(k))
        ir = torch.randperm(x_po.shape[0], generator=gk)[:cfg["lm_rows"]].to(dev)
        fx, Ax, G = (t[ir] for t in terms)
        blocks = [FactoredBlock(res_row, x_po[ir], fx, (Ax, G),
                                1.0 / math.sqrt(ir.numel() * qn))]
        if sup_x is not None and cfg["polish_sup"] > 0:
            js = torch.randperm(sup_x.shape[0], generator=gk)[:cfg["lm_sup_rows"]].to(dev)
            blocks.append(FactoredBlock(value_row, sup_x[js], None, (sup_P[js], sup_n2[js].sqrt()),
                                        math.sqrt(cfg["polish_sup"] / js.numel())))
        if fit and cfg["eq_weight"] > 0:
            blocks.append(FactoredBlock(value_row, xe_t, None, (Se_t, Se_n.sqrt()),
                                        math.sqrt(cfg["eq_weight"])))
        return FactoredRows(model, blocks)

    def val_loss():
        with torch.no_grad():
            r2 = _batched(lambda xb: pdre_residual(model, st, xb, Qt, Rt)
                          .square().sum((-1, -2)), x_va_d)
            v = float(r2.mean()) / qn
            if fit and cfg["eq_weight"] > 0:
                v += float(eq_loss())
        return v

    def save(completed: bool, lbfgs=None):
        if ckpt is None:
            return
        state["completed"] = completed
        train = {"model_current": model.state_dict(), "optimizer": opt.state_dict(),
                 "state": dict(state)}
        if lbfgs is not None:
            train["lbfgs"] = lbfgs.state_dict()
        save_checkpoint(ckpt, KIND, meta, {"model": best_sd, "train": train})

    run_epochs = cfg["epochs"] - state["epoch"]
    if stop_after is not None:
        run_epochs = min(run_epochs, int(stop_after))
    stop_early = bool(state["completed"] or state["adam_done"])
    bar = tqdm(total=cfg["epochs"], initial=state["epoch"], disable=not progress,
               desc=f"stage1 {getattr(system, 'name', '')}", unit="ep")
    if not state["completed"]:  # reloading a finished run costs it no training time
        state["seconds"] += setup_seconds
    t_start = time.perf_counter()
    ep_done = 0
    while not stop_early and ep_done < run_epochs:
        ep = state["epoch"]
        model.train()
        perm = torch.randperm(cfg["n_train"],
                              generator=torch.Generator().manual_seed(int(seed) * 100003 + ep))
        sperm = None if sup_x is None else torch.randperm(
            sup_x.shape[0], generator=torch.Generator().manual_seed(int(seed) * 7919 + ep))
        tot = 0.0
        for i in range(n_it):
            it = ep * n_it + i
            lr = cfg["lr_min"] + 0.5 * (cfg["lr"] - cfg["lr_min"]) * (
                1 + math.cos(math.pi * it / max(1, total_it)))
            for pg in opt.param_groups:
                pg["lr"] = lr
            xb = x_tr_d[perm[i * cfg["batch"]:(i + 1) * cfg["batch"]].to(dev)]
            if grow_c is not None and it < grow_it:
                # curriculum: the sampled box grows from 10 % to 100 % about the equilibrium
                # (characteristics leave the equilibrium, so the solution is built outward)
                alpha = 0.1 + 0.9 * it / grow_it
                xb = grow_c + alpha * (xb - grow_c)
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(xb, i, sperm)
            if not torch.isfinite(loss):
                raise DataError(f"stage-1 loss became {loss.item()} at epoch {ep}: the residual "
                                "overflowed (f or the weights too large for this domain?)")
            loss.backward()
            opt.step()
            tot += float(loss.detach())
        v = val_loss()
        state["history"].append([ep, tot / n_it, v])
        state["epoch"] = ep + 1
        if v < state["best_val"]:
            state.update(best_val=v, best_epoch=ep, bad_epochs=0)
            best_sd = copy.deepcopy(model.state_dict())
        else:
            state["bad_epochs"] += 1
        ep_done += 1
        bar.update(1)
        bar.set_postfix(train=f"{tot / n_it:.3g}", val=f"{v:.3g}", lr=f"{lr:.2g}")
        log.debug("epoch %d train %.4g val %.4g", ep, tot / n_it, v)
        if state["bad_epochs"] >= cfg["patience"]:
            log.info("early stop at epoch %d (best %d)", ep, state["best_epoch"])
            stop_early = True
        state["seconds"] += time.perf_counter() - t_start
        t_start = time.perf_counter()
        if ckpt is not None and (state["epoch"] % cfg["ckpt_every"] == 0):
            save(False)
    bar.close()
    state["adam_done"] = bool(stop_early or state["epoch"] >= cfg["epochs"])
    lbfgs = None
    if state["adam_done"] and cfg["polish_iters"] > 0 and not state["polish_done"]:
        units = None if stop_after is None else int(stop_after) - ep_done
        model.double().restore_buffers()  # the polish runs in float64, whatever the Adam dtype
        to_dtype(torch.float64)
        x_po = x_tr_d[:cfg["polish_n"]]
        terms = pdre_terms(st, x_po, Rt)  # fixed sample: f, A, CᵀR⁻¹C once
        if state["polish_evals"] == 0:
            model.load_state_dict(best_sd)  # start from the best Adam weights
            model.restore_buffers()
            state["lm_mu"] = cfg["lm_mu"]
        if cfg["polish_method"] == "lm":
            run = _lm_chunks(model, state, lambda k: lm_rows(k, x_po, terms), cfg["lm_gram"])
        else:
            run, lbfgs = _lbfgs_chunks(model, cfg, lbfgs_state,
                                       lambda: polish_loss(x_po, terms))
        best_sd = _polish(model, best_sd, state, cfg, units, run=run,
                          save=lambda: save(False, lbfgs), val_loss=val_loss,
                          progress=progress, name=getattr(system, "name", ""))
    completed = state["adam_done"] and (cfg["polish_iters"] <= 0 or state["polish_done"])
    save(completed, None if completed else lbfgs)

    final = InfoInvNet(**net_cfg)
    final.load_state_dict({k: v.to(torch.float64).cpu() for k, v in best_sd.items()})
    final.restore_buffers()
    final.eval()
    final.meta = meta
    metrics = stage1_metrics(final, system, Qn, Rn, x_val=x_va, grid=cfg["grid"],
                             seed=seed, equilibria=equilibria)
    metrics.update({"train_seconds": float(state["seconds"]), "epochs_run": state["epoch"],
                    "best_epoch": state["best_epoch"], "best_val_loss": state["best_val"],
                    "completed": bool(completed), "preset": cfg["name"], "seed": int(seed),
                    "dtype": cfg["dtype"], "Q": Qn.tolist(), "R": Rn.tolist(),
                    "system": meta["system"], "n_train": cfg["n_train"],
                    "riccati_targets": sup_info, "polish_evals": int(state["polish_evals"])})
    if out is not None:
        atomic_write_json(Path(out) / METRICS_NAME, metrics)
    return final, metrics


# --------------------------------------------------------------------------------------------
# polish (after Adam, in train_info): L-BFGS or Levenberg–Marquardt
# --------------------------------------------------------------------------------------------
def _lbfgs_chunks(model, cfg, lbfgs_state, loss_fn):
    """``run(n)``: at most ``n`` L-BFGS evaluations of the full-batch ``loss_fn()``; the
    optimizer (its state goes into the checkpoint)."""
    lb = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=1, max_eval=1,
                           history_size=int(cfg["polish_history"]), tolerance_grad=0.0,
                           tolerance_change=0.0, line_search_fn="strong_wolfe")
    if lbfgs_state is not None:
        lb.load_state_dict(lbfgs_state)

    def run(n):
        count = [0]

        def closure():
            lb.zero_grad(set_to_none=True)
            loss = loss_fn()
            loss.backward()
            count[0] += 1
            return loss

        lb.param_groups[0]["max_eval"] = lb.param_groups[0]["max_iter"] = n
        loss = float(lb.step(closure).detach())
        return count[0], loss, count[0] > 0

    return run, lb


def _lm_chunks(model, state, rows_at, gram):
    """``run(n)``: ``n`` Levenberg–Marquardt steps (:func:`~kkl_casadi.least_squares.lm_step`)
    on the rows ``rows_at(k)`` of step ``k``; the damping is carried in ``state``."""
    from .least_squares import lm_step

    def run(n):
        accepted, loss = 0, math.nan
        for i in range(n):
            res = lm_step(model, rows_at(state["polish_evals"] + i), state["lm_mu"],
                          gram_dtype=_DTYPES[gram])
            state["lm_mu"] = res["mu"]
            accepted += res["accepted"]
            loss = res["loss_after"]
        return n, loss, accepted > 0

    return run


def _polish(model, best_sd, state, cfg, units, *, run, save, val_loss, progress, name):
    """Polish after Adam in chunks of ``polish_chunk`` units (L-BFGS evaluations or LM steps,
    ``run(n) -> (done, loss, progressed)``); after each chunk the validation loss is taken,
    the best weights kept and the checkpoint written (``save()``, with the optimizer state, so
    a resume continues exactly).  ``units`` limits the chunks run in this call.  Returns the
    best state dict."""
    from tqdm.auto import tqdm

    chunk = int(cfg["polish_chunk"])
    bar = tqdm(total=cfg["polish_iters"], initial=state["polish_evals"], disable=not progress,
               desc=f"stage1 polish ({cfg['polish_method']}) {name}", unit="it")
    t0 = time.perf_counter()
    done_units = 0
    model.train()
    while state["polish_evals"] < cfg["polish_iters"] and (units is None or done_units < units):
        done, loss, progressed = run(min(chunk, cfg["polish_iters"] - state["polish_evals"]))
        state["polish_evals"] += done
        v = val_loss()
        state["polish_history"].append([state["polish_evals"], loss, v])
        finite = math.isfinite(v) and all(bool(torch.all(torch.isfinite(p)))
                                          for p in model.parameters())
        if finite and v < state["best_val"]:
            state.update(best_val=v, best_epoch=state["epoch"])
            best_sd = copy.deepcopy(model.state_dict())
        bar.update(done)
        bar.set_postfix(loss=f"{loss:.3g}", val=f"{v:.3g}")
        log.debug("polish %d loss %.4g val %.4g", state["polish_evals"], loss, v)
        if not finite or not progressed:
            log.warning("stage-1 polish stopped after %d (%s); keeping the best weights",
                        state["polish_evals"], "non-finite" if not finite else "no progress")
            model.load_state_dict(best_sd)
            state["polish_done"] = True
        state["polish_done"] = state["polish_done"] or \
            state["polish_evals"] >= cfg["polish_iters"]
        done_units += 1
        state["seconds"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        save()
        if state["polish_done"]:
            break
    bar.close()
    return best_sd


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------
def load_info_inv(path: str | Path, *, expect: Mapping[str, Any] | None = None) -> InfoInvNet:
    """Load a trained ``P̂⁻¹`` written by :func:`train_info`.

    Parameters
    ----------
    path : path
        The output directory (``info_inv.pt`` inside it) or the checkpoint file itself.
    expect : mapping, optional
        Metadata that must match (e.g. ``{"fingerprint": system.fingerprint}``).

    Returns
    -------
    InfoInvNet
        float64, eval mode; ``x (..., nx) -> P̂⁻¹(x) (..., nx, nx)``; ``.meta`` holds the
        checkpoint metadata (system, fingerprint, Q, R, preset, seed).

    Raises
    ------
    CheckpointError
        Missing file, another kind of checkpoint, a foreign/corrupt file, mismatched ``expect``.
    """
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    meta, state = load_checkpoint(p, KIND, expect=expect)
    try:
        net = InfoInvNet(**meta["architecture"])
        net.load_state_dict({k: v.to(torch.float64) for k, v in state["model"].items()})
    except (KeyError, TypeError, RuntimeError, ConfigError, DataError) as exc:
        raise CheckpointError(f"{p} is an info_inv checkpoint but cannot be rebuilt: {exc}") \
            from exc
    net.eval()
    net.meta = meta
    return net


class ConstantInfoInv(nn.Module):
    """A constant SPD ``P⁻¹(x) ≡ S`` (exact for a linear plant: the Kalman covariance of the ARE).

    Stands in for a trained :class:`InfoInvNet` wherever a frozen stage-1 model is expected,
    e.g. ``train_observer(linear_system, ConstantInfoInv(S), Q, R, ...)``.
    """

    def __init__(self, S):
        super().__init__()
        S = np.asarray(S, dtype=float)
        if S.ndim != 2 or S.shape[0] != S.shape[1] or not np.allclose(S, S.T):
            raise ConfigError(f"S must be a symmetric square matrix, got shape {S.shape}")
        if np.linalg.eigvalsh(S).min() <= 0:
            raise ConfigError("S must be positive definite")
        self.register_buffer("S", torch.as_tensor(S))

    def forward(self, x: Tensor) -> Tensor:
        return self.S.to(x).expand(*x.shape[:-1], *self.S.shape)
