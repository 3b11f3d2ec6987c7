"""Stage-2 polish after Adam: Levenberg–Marquardt on the residuals of eq:loss_L.

Every stage-2 loss is a mean of squared residuals (:func:`~.losses.kkl_residuals`): ℓ_pde of
``∂T̂/∂x f − φ̂(T̂(x), h(x))``, ℓ_inv of ``τ̂(T̂(x)) − x``, ℓ_opt of the gain mismatch.  Adam
leaves these fits at a floor set by its step noise; the floor is a bias of the observer
(a wrong immersion shifts the latent trajectory, a wrong inverse shifts x̂), and where it lies
varies from seed to seed.  A damped Gauss–Newton step
(:func:`~kkl_casadi.least_squares.lm_step`) on random subsets of the training points uses the
least-squares structure instead of the gradient only.  The rows of one training point are

.. math::  \\big[\\sqrt{w_{pde}}\\, r_{pde},\\; \\sqrt{w_{inv}}\\, r_{inv},\\;
           (\\sqrt{w_{pde,state}}\\, r_{pde,state},)\\; \\sqrt{w_{opt}}\\, r_{opt}\\big],

with ``r_opt`` the variant's ℓ_opt residual (for the latent form also the measurement-gain
term, scaled by ``√(w_gain · y_radius² / (ny + 2))``), so ``‖rows‖²`` averaged over the points
is the training loss ``w_pde ℓ_pde + w_inv ℓ_inv + w_opt ℓ_opt`` itself.  The polish runs in
float64 on a copy of the model; the result is cast back to the training dtype.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn
from torch.func import functional_call

from ..least_squares import ResidualBlock, lm_step
from ..seeding import generator
from .losses import bind_input, gain_scale, kkl_residuals, sample_ball
from .model import Cast

Tensor = torch.Tensor


class _PointRows(nn.Module):
    """``(x (nx,) or (x, u) (nx + nu,), e (nz,)) -> rows`` of one training point (functional
    in the model's parameters: :func:`torch.func.functional_call`)."""

    def __init__(self, model: nn.Module, tsys, info: nn.Module, R_inv: Tensor, l_opt, cfg):
        super().__init__()
        self.model, self.info = model, Cast(info)
        self.tsys, self.R_inv, self.l_opt = tsys, R_inv, l_opt
        ny = R_inv.shape[0]
        self.w = {"pde": math.sqrt(cfg["w_pde"]), "inv": math.sqrt(cfg["w_inv"]),
                  "opt": math.sqrt(cfg["w_opt"]),
                  "gain": math.sqrt(cfg["w_opt"] * cfg["w_gain"]
                                    * gain_scale(ny, cfg["radius"])),
                  "pde_state": math.sqrt(cfg["w_pde_state"])}

    def forward(self, x: Tensor, e: Tensor) -> Tensor:
        m = self.model
        mats = m.phi.matrices()
        b = bind_input(x[None], m.tau.n_out, self.tsys, self.info,
                       lambda z, y: m.phi.apply(mats, z, y),
                       lambda z, y: m.phi.apply_jac(mats, z, y),
                       lambda z, y: m.phi.apply_jac_y(mats, z, y),
                       latent_input=m.latent_input)
        r = kkl_residuals(m.T, m.tau, b.phi, b.f, b.h, b.A, b.C, b.info_inv, self.R_inv, b.x,
                          e[None], l_opt=self.l_opt, phi_jac=b.phi_jac,
                          phi_jac_y=b.phi_jac_y, pde_state=self.w["pde_state"] > 0)
        rows = [self.w["pde"] * r["pde"], self.w["inv"] * r["inv"]]
        if self.w["pde_state"] > 0:
            rows.append(self.w["pde_state"] * r["pde_state"])
        if self.l_opt == "paper":
            rows.append(self.w["opt"] * r["paper"])
        elif self.l_opt == "latent":
            rows += [self.w["opt"] * r["latent"], self.w["gain"] * r["gain"].flatten(1)]
        return torch.cat(rows, -1)[0]


def lm_polish(model: nn.Module, tsys, info: nn.Module, R_inv: Tensor, l_opt, cfg: dict,
              x_train: Tensor, *, seed: int, start: int = 0, steps: int | None = None,
              state: dict | None = None, bar=None) -> dict:
    """Levenberg–Marquardt steps ``start .. steps`` on eq:loss_L, in place on ``model``.

    Step ``k`` draws ``cfg["lm_points"]`` training points and their latent perturbations from
    ``(seed, k)`` alone, so a resumed polish repeats an uninterrupted one.  ``state`` carries
    the damping ``mu`` between calls.  Returns ``state`` with ``mu``, ``accepted`` (count)
    and ``loss`` (the last step's mean loss on its points).
    """
    steps = cfg["lm_steps"] if steps is None else steps
    state = dict({"mu": cfg["lm_mu"], "accepted": 0, "loss": math.nan}, **(state or {}))
    if start >= steps:
        return state
    dt, dev = x_train.dtype, x_train.device
    work = copy.deepcopy(model).to(torch.float64)
    rows_mod = _PointRows(work, tsys, info, R_inv.to(torch.float64), l_opt, cfg)
    n = int(cfg["lm_points"])

    def fun(params, buffers, x, e):
        tensors = {"model." + k: v for k, v in params.items()}
        tensors.update({"model." + k: v for k, v in buffers.items()})
        return functional_call(rows_mod, tensors, (x, e))

    for k in range(start, steps):
        g = generator(seed, mult=2_000_003, offset=k)
        idx = torch.randint(0, x_train.shape[0], (n,), generator=g)
        xb = x_train[idx.to(dev)].to(torch.float64)
        e = sample_ball(n, work.T.n_out, cfg["radius"], g).to(device=dev, dtype=torch.float64)
        # rows scaled by 1/√n: ‖r‖² is the mean loss on these points
        res = lm_step(work, [ResidualBlock(fun, (xb, e), scale=1.0 / math.sqrt(n))],
                      state["mu"])
        state["mu"] = res["mu"]
        state["accepted"] += int(res["accepted"])
        state["loss"] = res["loss_after"]
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{res['loss_after']:.3e}", mu=f"{res['mu']:.1e}")
    with torch.no_grad():
        for p, q in zip(model.parameters(), work.parameters()):
            p.copy_(q.to(dt))
    return state
