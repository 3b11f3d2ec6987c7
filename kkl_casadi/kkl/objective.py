"""The stage-2 objective eq:loss_L bound to one model (:class:`LossContext`), the validation
metrics of a trained observer (:func:`evaluate_losses`) and the objective from those metrics
(:func:`selection_loss`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError
from ..options import VARIANTS
from ..seeding import generator
from ..weights import weight_matrix
from .losses import bind_input, kkl_losses, sample_ball
from .model import KKLModel, KKLObserver, Cast

Tensor = torch.Tensor

__all__ = ["LossContext", "evaluate_losses", "selection_loss"]


class LossContext:
    """Everything eq:loss_L needs (the model, the exported system, P̂⁻¹, R⁻¹, the form of
    ℓ_opt and its weights), bound once; :meth:`losses` evaluates it on samples."""

    def __init__(self, model: KKLModel, tsys, info_inv, R_inv: Tensor, l_opt, *,
                 w_gain: float = 1.0, radius: float = 0.1, pde_state: bool = False):
        self.model, self.tsys, self.info, self.R_inv, self.l_opt = model, tsys, info_inv, \
            R_inv, l_opt
        self.w_gain, self.radius, self.pde_state = float(w_gain), float(radius), bool(pde_state)

    def losses(self, x: Tensor, e: Tensor, *, l_opt, diagnostics: bool = False):
        """eq:loss_L on the samples ``x`` (states, or joint points ``(x, u)`` with inputs)."""
        m = self.model
        mats = m.phi.matrices()
        apply, apply_jac, apply_jac_y = m.phi.apply, m.phi.apply_jac, m.phi.apply_jac_y
        # φ̂ is differentiated once in the parameters here (∂φ̂/∂z in closed form), so the
        # neuron loop runs without autograd (implicit-function gradient, see ren_apply)
        b = bind_input(x, m.tau.n_out, self.tsys, self.info,
                       lambda z, y: apply(mats, z, y, implicit_grad=True),
                       lambda z, y: apply_jac(mats, z, y, implicit_grad=True),
                       lambda z, y: apply_jac_y(mats, z, y, implicit_grad=True),
                       latent_input=m.latent_input)
        return kkl_losses(m.T, m.tau, b.phi, b.f, b.h, b.A, b.C, b.info_inv, self.R_inv, b.x,
                          e, l_opt=l_opt, with_diagnostics=diagnostics, w_gain=self.w_gain,
                          y_radius=self.radius, phi_jac=b.phi_jac, phi_jac_y=b.phi_jac_y,
                          pde_state=self.pde_state)


def evaluate_losses(observer: KKLObserver, info_inv: nn.Module, R, x: Tensor, *,
                    radius: float = 0.1, seed: int = 0, chunk: int = 2048) -> dict[str, float]:
    """Validation metrics (the ``stage2`` block of metrics.json) of an observer on the points ``x``.

    Returns ``l_pde``, ``l_inv``, ``l_pde_state`` (ℓ_pde in the state's units,
    :func:`~.losses.kkl_losses`), ``l_opt`` (the variant's own form, or the paper's for the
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
    ctx = LossContext(observer.model, tsys, Cast(info_inv), R_inv, None, w_gain=w_gain,
               radius=radius)
    gen = generator(seed, offset=7919)
    e_all = sample_ball(x.shape[0], observer.nz, radius, gen).to(device=x.device, dtype=d)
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
        "l_pde": res["l_pde"], "l_inv": res["l_inv"], "l_pde_state": res["l_pde_state"],
        "l_opt": res["l_opt_latent"] if variant_lopt == "latent" else res["l_opt_paper"],
        "l_opt_rel": res["opt_num"] / res["opt_den"] if res["opt_den"] > 0 else float("nan"),
        "l_opt_paper": res["l_opt_paper"], "l_opt_latent": res["l_opt_latent"],
        "l_gain": res["l_gain"],
        "gain_rel": res["gain_num"] / res["gain_den"] if res["gain_den"] > 0 else float("nan"),
        "contraction_rate": float(observer.certificate()[1]),
    }
    return metrics


def selection_loss(metrics: Mapping[str, float], cfg: Mapping[str, Any], variant: str) -> float:
    """The training objective ``w_pde ℓ_pde + w_inv ℓ_inv (+ w_opt ℓ_opt)`` (eq:loss_L) from
    validation metrics (:func:`evaluate_losses`); ℓ_opt counts only for the variants trained
    on it."""
    loss = cfg["w_pde"] * metrics["l_pde"] + cfg["w_inv"] * metrics["l_inv"]
    if VARIANTS[variant]["l_opt"] is not None and cfg["w_opt"] > 0:
        loss += cfg["w_opt"] * metrics["l_opt"]
    if cfg.get("w_pde_state", 0.0) > 0:
        loss += cfg["w_pde_state"] * metrics["l_pde_state"]
    return float(loss)
