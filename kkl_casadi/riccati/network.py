"""The SPD network ``P̂⁻¹(x; θ_P)`` of stage 1 and a constant stand-in.
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError
from ..seeding import no_global_rng

log = logging.getLogger(__name__)
Tensor = torch.Tensor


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
    """``x (..., n_in) -> P̂⁻¹(x) (..., nx, nx)``, symmetric positive definite by construction.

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
        State dimension (the size of ``P̂⁻¹``).
    domain : (lower, upper)
        The box of the network's inputs (length ``n_in``); they are scaled to ``[-1, 1]`` with
        it.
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
        detectable equilibrium, where eq:PDRE reduces to the ARE).  Length ``n_in``.
    n_in : int, optional
        Input dimension (default ``nx``); ``nx + nu`` for ``P̂⁻¹(x, u)`` of a system with known
        inputs, whose input is the joint point ``(x, u)`` (:mod:`kkl_casadi.riccati.view`).
    """

    def __init__(self, nx: int, domain, hidden: Sequence[int] = (64, 64, 64),
                 eps: float | None = None, ref: Any = None, anchor: Any = None,
                 n_in: int | None = None):
        super().__init__()
        if not isinstance(nx, (int, np.integer)) or nx < 1:
            raise ConfigError(f"nx must be a positive integer, got {nx!r}")
        nx = int(nx)
        n_in = nx if n_in is None else n_in
        if not isinstance(n_in, (int, np.integer)) or n_in < nx:
            raise ConfigError(f"n_in must be an integer >= nx = {nx}, got {n_in!r}")
        n_in = int(n_in)
        hidden = tuple(int(h) for h in hidden)
        if not hidden or min(hidden) < 1:
            raise ConfigError(f"hidden must be a non-empty sequence of positive widths: {hidden}")
        lower, upper = _as_domain(domain, n_in)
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
            if anchor.shape != (n_in,) or not np.all(np.isfinite(anchor)):
                raise ConfigError(f"anchor must be a finite point of length {n_in}, got "
                                  f"{anchor}")
            if eps >= lam.min():
                raise ConfigError(f"eps={eps} must be below lambda_min(ref)={lam.min()} "
                                  "when an anchor is used")
            chol = np.linalg.cholesky(ref - eps * np.eye(nx))
        else:
            chol = np.linalg.cholesky(ref)
        self.nx, self.n_in, self.hidden, self.eps = nx, n_in, hidden, eps
        self._config = {"nx": nx, "domain": [lower.tolist(), upper.tolist()],
                        "hidden": list(hidden), "eps": eps, "ref": ref.tolist(),
                        "anchor": None if anchor is None else anchor.tolist()}
        if n_in != nx:  # autonomous checkpoints keep their config unchanged
            self._config["n_in"] = n_in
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
            np.zeros(n_in) if anchor is None else (anchor - 0.5 * (lower + upper))
            / (0.5 * (upper - lower))))
        self.register_buffer("_eye", torch.eye(nx, dtype=torch.float64))
        layers: list[nn.Module] = []
        width = n_in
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
        to float32 and the anchor would no longer be exact (tests/test_riccati.py checks both)."""
        with no_global_rng():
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
        if x.shape[-1:] != (self.n_in,):
            raise DataError(f"x must have shape (..., {self.n_in}), got {tuple(x.shape)}"
                            + ("; P̂⁻¹(x, u) takes the joint point (x, u)"
                               if self.n_in != self.nx else ""))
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
        :meth:`forward` (used by :mod:`kkl_casadi.riccati.gram`)."""
        ML = self._factor_from_raw(raw)
        return ML @ ML.transpose(-1, -2) + self.eps * self._eye

    def forward(self, x: Tensor) -> Tensor:
        ML = self.cholesky_factor(x)
        return ML @ ML.transpose(-1, -2) + self.eps * self._eye

    def jvp(self, x: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """``P̂⁻¹(x)`` and its directional derivative ``D P̂⁻¹(x)[v]`` (``L_f P̂⁻¹`` for ``v = f``).

        Forward mode: the tangent of the MLP is propagated by hand next to its value
        (``ż = W ȧ``, ``ȧ' = (1 − tanh²z) ż``), the head by :func:`torch.func.jvp`; equal to
        ``torch.func.jvp(self, (x,), (v,))`` (tests/test_riccati.py) and cheaper to train through
        (benchmarks/bench_lm_gram.py measures it).  Used by :func:`pdre_residual`.
        """
        dt = self._half.dtype
        raw, rawd, _ = self.mlp_with_tangent(None, (x.to(dt) - self._centre) / self._half,
                                             v.to(dt) / self._half)
        return torch.func.jvp(self.from_raw, (raw,), (rawd,))

    def mlp_with_tangent(self, params, s, ds=None, probes=None):
        """The MLP at scaled inputs ``s`` with tangent ``ds`` (or None), anchor-shifted.

        ``params``: a dict of parameters to use instead of the module's (functional use);
        ``probes[j] = (e, ė, e_a)`` are added to the pre-activations ``z, ż, z_a`` (at ``s``,
        its tangent, the anchor) of linear layer ``j`` (see :mod:`kkl_casadi.riccati.gram`).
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
