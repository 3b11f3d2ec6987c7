"""The stage-2 Levenberg–Marquardt polish (kkl_casadi.kkl.polish).

Its rows must be the training loss itself: the mean over points of ‖rows‖² equals
``w_pde ℓ_pde + w_inv ℓ_inv + w_opt ℓ_opt`` of :func:`kkl_losses` (the batched loss Adam
trains on) at float64 precision, for every ℓ_opt form; a polish step lowers that loss; an
interrupted polish resumes to the same weights.
"""

import copy
import math

import numpy as np
import pytest
import torch
from torch.func import functional_call, vmap

from kkl_casadi.kkl import build_model, kkl_losses, sample_ball, train_observer
from kkl_casadi.kkl.polish import _PointRows, lm_polish
from kkl_casadi.options import STAGE2_PRESETS as PRESETS
from kkl_casadi.riccati import ConstantInfoInv
from kkl_casadi.seeding import generator
from kkl_casadi.systems import get_system

CFG = dict(PRESETS["smoke"], w_pde=1.3, w_inv=0.7, w_opt=2.0, w_gain=5.0, radius=0.2,
           lm_points=24, lm_steps=4, lm_mu=1e-3)


def _setup(latent="noderen"):
    system = get_system("vdp")
    tsys = system.to_torch()
    model = build_model(2, 1, system.domain, CFG, latent, generator(3))
    info = ConstantInfoInv(np.array([[2.0, 0.3], [0.3, 1.5]]))
    R_inv = torch.tensor([[1.0 / 0.7]], dtype=torch.float64)
    g = generator(5)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in system.domain)
    x = lo + (hi - lo) * torch.rand(40, 2, generator=g, dtype=torch.float64)
    return system, tsys, model, info, R_inv, x


@pytest.mark.parametrize("l_opt,latent,w_state", [
    ("latent", "noderen", 0.0), ("paper", "noderen", 0.0), (None, "noderen", 0.0),
    (None, "linear", 0.0), ("latent", "noderen", 0.8), (None, "noderen", 0.8)])
def test_rows_are_the_training_loss(l_opt, latent, w_state):
    system, tsys, model, info, R_inv, x = _setup(latent)
    e = sample_ball(x.shape[0], 4, CFG["radius"], generator(7))
    cfg = dict(CFG, w_pde_state=w_state)
    rows_mod = _PointRows(model, tsys, info, R_inv, l_opt, cfg)
    params = {k: v.detach() for k, v in rows_mod.named_parameters()}
    buffers = dict(rows_mod.named_buffers())
    rows = vmap(lambda xi, ei: functional_call(rows_mod, {**params, **buffers}, (xi, ei)))(x, e)
    mats = model.phi.matrices()
    ls = kkl_losses(model.T, model.tau, lambda z, y: model.phi.apply(mats, z, y), tsys.f, tsys.h,
                    tsys.A, tsys.C, info, R_inv, x, e, l_opt=l_opt, w_gain=CFG["w_gain"],
                    y_radius=CFG["radius"], pde_state=True)
    want = CFG["w_pde"] * ls["l_pde"] + CFG["w_inv"] * ls["l_inv"] \
        + w_state * ls["l_pde_state"]
    if l_opt is not None:
        want = want + CFG["w_opt"] * ls["l_opt"]
    got = rows.square().sum(-1).mean()
    assert rows.shape[-1] == {"latent": 4 + 2 + 2 + 2, "paper": 4 + 2 + 2,
                              None: 4 + 2}[l_opt] + (2 if w_state else 0)
    assert float(got.detach()) == pytest.approx(float(want.detach()), rel=1e-12)


def test_polish_lowers_the_loss_and_resumes_exactly():
    system, tsys, model, info, R_inv, x = _setup()
    e = sample_ball(x.shape[0], 4, CFG["radius"], generator(11))

    def loss(m):
        mats = m.phi.matrices()
        ls = kkl_losses(m.T, m.tau, lambda z, y: m.phi.apply(mats, z, y), tsys.f, tsys.h, tsys.A,
                        tsys.C, info, R_inv, x, e, l_opt="latent", w_gain=CFG["w_gain"],
                        y_radius=CFG["radius"])
        return float((CFG["w_pde"] * ls["l_pde"] + CFG["w_inv"] * ls["l_inv"]
                      + CFG["w_opt"] * ls["l_opt"]).detach())

    before = loss(model)
    whole = copy.deepcopy(model)
    st = lm_polish(whole, tsys, info, R_inv, "latent", CFG, x, seed=2)
    assert st["accepted"] >= 3
    assert loss(whole) < 0.5 * before
    # the same four steps in two calls (a resumed run), the damping carried in the state
    parts = copy.deepcopy(model)
    st1 = lm_polish(parts, tsys, info, R_inv, "latent", CFG, x, seed=2, start=0, steps=2)
    st2 = lm_polish(parts, tsys, info, R_inv, "latent", CFG, x, seed=2, start=2, steps=4,
                    state=st1)
    assert st2["mu"] == st["mu"] and st2["accepted"] == st["accepted"]
    for a, b in zip(whole.state_dict().values(), parts.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_train_observer_resumes_inside_the_polish(tmp_path, monkeypatch):
    """A run interrupted after Adam and the first LM chunk, then rerun, ends with the weights of
    an uninterrupted run."""
    from kkl_casadi.kkl import polish
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    cfg = {"iters": 20, "lm_steps": 4, "lm_points": 16, "lm_chunk": 2, "val_every": 20,
           "ckpt_every": 20}
    ref, _ = train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke", seed=4,
                            progress=False, options=cfg)
    real = polish.lm_polish

    def interrupted(*args, start=0, **kwargs):
        if start == 2:
            raise KeyboardInterrupt
        return real(*args, start=start, **kwargs)

    out = tmp_path / "s2"
    monkeypatch.setattr(polish, "lm_polish", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke", seed=4,
                       out=out, progress=False, options=cfg)
    monkeypatch.setattr(polish, "lm_polish", real)
    res, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke", seed=4,
                            out=out, progress=False, options=cfg)
    assert m["lm_steps"] == 4 and math.isfinite(m["l_pde"])
    for a, b in zip(ref.model.state_dict().values(), res.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
