"""Stage 2: Ψ̂_KKL (Prop. 2), the losses (eq:loss_L), the observer object, training/checkpoints."""

import copy

import casadi as ca
import numpy as np
import pytest
import torch
from scipy import linalg
from torch import nn

import kkl_casadi.kkl.objective as objective
import kkl_casadi.kkl.train as kkl
from kkl_casadi.kkl import run as kkl_run
from kkl_casadi.options.stage2 import ADDED_OPTIONS
from kkl_casadi.sampling import uniform_points
from kkl_casadi.seeding import generator
from kkl_casadi import systems
from kkl_casadi.options import resolve_stage2_options
from kkl_casadi.riccati import ConstantInfoInv as ConstInfo
from kkl_casadi.errors import CheckpointError, ConfigError, DataError
from kkl_casadi.integrate import rk4_step
from kkl_casadi.sampling import trajectory_points
from helpers import oscillator
from kkl_casadi.kkl import (PRESETS, VARIANTS, KKLModel, KKLObserver, build_model,
                            load_observer, train_observer)
from kkl_casadi.kkl import ScaledMLP, kkl_losses, sample_ball
from kkl_casadi.kkl.noderen import LinearLatent

D64 = torch.float64


class Affine(nn.Module):
    def __init__(self, M, c=None):
        super().__init__()
        M = np.asarray(M, float)
        self.register_buffer("M", torch.as_tensor(M))
        self.register_buffer("c", torch.zeros(M.shape[0], dtype=D64) if c is None
                             else torch.as_tensor(c))
        self.n_in, self.n_out = M.shape[1], M.shape[0]

    def forward(self, x):
        return x @ self.M.T + self.c


def _smoke_model(sysm, latent="noderen", affine=False, seed=0):
    cfg = dict(PRESETS["smoke"], affine_injection=affine)
    g = torch.Generator().manual_seed(seed)
    x = uniform_points(64, sysm.domain, g, D64)
    model = build_model(sysm.nx, sysm.ny, sysm.domain, cfg, latent, g, x_ref=x)
    with torch.no_grad():  # move away from the initial values (non-trivial curvature)
        for p in model.phi.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=D64))
    return model


def _reference_psi(obs: KKLObserver, sysm, xhat):
    """Slow reference: per-sample torch.autograd Jacobians and full Hessians, A from CasADi."""
    F = torch.autograd.functional
    m = obs.model
    out = []
    for xi in xhat:
        A = torch.as_tensor(np.array(sysm.A(xi.numpy())), dtype=D64)
        y0 = torch.as_tensor(np.array(sysm.h(xi.numpy())).ravel(), dtype=D64)
        JT = F.jacobian(m.T, xi)
        z0 = m.T(xi).detach()
        phi0 = m.phi(z0, y0).detach()
        Jphi = F.jacobian(lambda z: m.phi(z, y0), z0)
        Jtau = F.jacobian(m.tau, z0)
        dJ = torch.stack([F.hessian(lambda z, i=i: m.tau(z)[i], z0) @ phi0
                          for i in range(obs.nx)])
        psi = -A @ Jtau + Jtau @ Jphi + dJ
        out.append(-psi @ JT)
    return torch.stack(out)


@pytest.mark.parametrize("sysname", ["vdp", "duffing"])
def test_psi_kkl_matches_slow_autograd_reference(sysname):
    sysm = systems.van_der_pol() if sysname == "vdp" else systems.reverse_duffing()
    model = _smoke_model(sysm, affine=False)
    obs = KKLObserver(model, "kkl_opt", system=sysm)
    g = torch.Generator().manual_seed(5)
    xhat = uniform_points(6, sysm.domain, g, D64)
    got = obs.psi_kkl(xhat).detach()
    ref = _reference_psi(obs, sysm, xhat)
    assert got.shape == (6, 2, 2)
    assert torch.allclose(got, ref, atol=1e-10, rtol=0), float((got - ref).abs().max())
    assert float(ref.abs().max()) > 1e-3  # non-trivial


@pytest.mark.parametrize("nz", [2, 4])
def test_affine_maps_give_T_pinv_G_C(nz):
    """T linear from the Sylvester equation TA = FT + GC, τ = T⁺: Ψ̂_KKL = T⁺GC exactly."""
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    C = np.array([[1.0, 0.0]])
    sysm = systems.linear(A, C)
    rng = np.random.default_rng(nz)
    Fm = -np.diag(np.arange(1.0, nz + 1)) + 0.3 * np.triu(rng.standard_normal((nz, nz)), 1)
    G = rng.standard_normal((nz, 1))
    T = linalg.solve_sylvester(-Fm, A, G @ C)
    assert np.allclose(T @ A, Fm @ T + G @ C, atol=1e-12)
    Tp = np.linalg.pinv(T)
    model = KKLModel(Affine(T), Affine(Tp), LinearLatent.from_matrices(Fm, G))
    obs = KKLObserver(model, "kkl_heuristic", system=sysm)
    xhat = torch.randn(5, 2, dtype=D64)
    got = obs.psi_kkl(xhat).detach().numpy()
    want = Tp @ G @ C
    assert np.allclose(got, np.broadcast_to(want, got.shape), atol=1e-10, rtol=0)


def test_skip_path_represents_affine_maps_exactly():
    """ScaledMLP(skip=True) holds the exact affine T, τ = T⁺ of a linear plant (MLP part zero):
    Ψ̂_KKL = T⁺GC as with plain affine maps; without the key (old checkpoints) no skip path."""
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    C = np.array([[1.0, 0.0]])
    sysm = systems.linear(A, C)
    Fm = np.array([[-1.0, 0.4, 0.0, 0.1], [0.0, -2.0, 0.3, 0.0], [0.0, 0.0, -3.0, 0.2],
                   [0.0, 0.0, 0.0, -4.0]])
    G = np.array([[1.0], [-0.5], [0.25], [2.0]])
    T = linalg.solve_sylvester(-Fm, A, G @ C)
    Tp = np.linalg.pinv(T)

    def affine_mlp(M, n_in, n_out, in_scale):
        net = ScaledMLP(n_in, n_out, 8, 2, in_center=np.zeros(n_in), in_scale=in_scale,
                        dtype=D64, skip=True)
        with torch.no_grad():
            net.linears[-1].weight.zero_()
            net.skip.weight.copy_(torch.as_tensor(M * np.asarray(in_scale)[None, :]))
        return net
    Tn = affine_mlp(T, 2, 4, [2.0, 3.0])
    taun = affine_mlp(Tp, 4, 2, [0.5, 1.0, 1.5, 2.0])
    x = torch.randn(7, 2, dtype=D64)
    assert torch.allclose(Tn(x), x @ torch.as_tensor(T).T, atol=1e-14, rtol=0)
    obs = KKLObserver(KKLModel(Tn, taun, LinearLatent.from_matrices(Fm, G)), "kkl_heuristic",
                      system=sysm)
    got = obs.psi_kkl(x).detach().numpy()
    assert np.allclose(got, np.broadcast_to(Tp @ G @ C, got.shape), atol=1e-12, rtol=0)
    cfg = {k: v for k, v in PRESETS["smoke"].items() if k != "skip"}
    old = build_model(2, 1, sysm.domain, cfg, "noderen", torch.Generator().manual_seed(0))
    assert old.T.skip is None and old.tau.skip is None
    new = build_model(2, 1, sysm.domain, PRESETS["smoke"], "noderen",
                      torch.Generator().manual_seed(0))
    assert new.T.skip is not None and float(new.T.skip.weight.detach().abs().max()) == 0.0


def test_linear_oracle_losses_vanish_for_the_optimal_observer():
    """Linear plant: T = I, τ = I, φ = (A − K_opt C) z + K_opt y, P̂⁻¹ = S (ARE) gives
    ℓ_pde = ℓ_inv = ℓ_opt = 0 in both forms; a heuristic Bessel KKL has ℓ_opt > 0."""
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.eye(2), np.array([[0.5]])
    sysm = systems.linear(A, C)
    S = linalg.solve_continuous_are(A.T, C.T, Q, R)
    K = S @ C.T @ np.linalg.inv(R)
    from linear_check.riccati import solve_filter_are
    sol = solve_filter_are(A, C, Q, R)  # linear_check's K_opt (python-control)
    assert np.allclose(sol.K_opt, K, rtol=0, atol=1e-12 * np.abs(K).max())
    assert np.allclose(sol.S, S, rtol=0, atol=1e-12 * np.abs(S).max())
    K = np.asarray(sol.K_opt)
    # the ARE itself, through the information form P = S⁻¹ (App. A): python-control's lqe
    # and scipy share one CARE solver, this residual does not
    P = np.linalg.inv(S)
    assert np.allclose(P @ A + A.T @ P + P @ Q @ P - C.T @ np.linalg.inv(R) @ C, 0, rtol=0,
                       atol=1e-12)
    ts = sysm.to_torch()
    R_inv = torch.as_tensor(np.linalg.inv(R))
    g = torch.Generator().manual_seed(0)
    x = uniform_points(50, sysm.domain, g, D64)
    e = sample_ball(50, 2, 0.1, g)

    def losses(T, tau, lat):
        mats = lat.matrices()
        return kkl_losses(T, tau, lambda z, y: lat.apply(mats, z, y), ts.f, ts.h, ts.A, ts.C,
                          ConstInfo(S), R_inv, x, e, l_opt="paper", with_diagnostics=True)
    out = losses(Affine(np.eye(2)), Affine(np.eye(2)), LinearLatent.from_matrices(A - K @ C, K))
    for k in ("l_pde", "l_inv", "l_pde_state", "l_opt_paper", "l_opt_latent", "l_gain"):
        assert float(out[k]) < 1e-24, (k, float(out[k]))
    assert float(out["opt_den"]) > 1e-4
    assert abs(float(out["gain_den"]) - float((K ** 2).sum())) < 1e-12
    # heuristic: Bessel D, T from Sylvester, τ = T⁻¹ -> exact KKL (ℓ_pde = ℓ_inv = 0) but
    # its gain T⁻¹FC is not K_opt C
    lat = LinearLatent(2, 1, poles="bessel", dtype=D64)
    Dm, Fm = lat.D.numpy(), lat.F.numpy()
    T = linalg.solve_sylvester(-Dm, A, Fm @ C)
    out = losses(Affine(T), Affine(np.linalg.inv(T)), lat)
    assert float(out["l_pde"]) < 1e-20 and float(out["l_inv"]) < 1e-20
    rel = float(out["opt_num"] / out["opt_den"])
    gain = np.linalg.inv(T) @ Fm
    assert rel > 0.05 and not np.allclose(gain, K, rtol=0.05)
    # measurement gain of the affine observer: ∂τ/∂z ∂φ/∂y = T⁻¹F, against K_opt; the
    # latent ℓ_opt adds w_gain · r²/(ny + 2) · ‖T⁻¹F − K_opt‖_F² (closed-form ball average)
    gnum = float(((gain - K) ** 2).sum())
    assert abs(float(out["gain_num"]) - gnum) <= 1e-12 * gnum
    assert abs(float(out["l_gain"]) - 0.1 ** 2 / 3 * gnum) <= 1e-12 * gnum
    mats = lat.matrices()
    base = dict(l_opt="latent", with_diagnostics=True)
    args = (Affine(T), Affine(np.linalg.inv(T)), lambda z, y: lat.apply(mats, z, y), ts.f, ts.h,
            ts.A, ts.C, ConstInfo(S), R_inv, x, e)
    w2 = kkl_losses(*args, **base, w_gain=2.0)
    w0 = kkl_losses(*args, **base, w_gain=0.0)
    assert abs(float(w2["l_opt"] - w0["l_opt"]) - 2 * float(out["l_gain"])) <= 1e-12 * gnum
    # the closed-form ∂φ/∂y of apply_jac_y gives the same loss as jacrev
    cf = kkl_losses(*args, **base, w_gain=2.0,
                    phi_jac_y=lambda z, y: lat.apply_jac_y(mats, z, y))
    assert abs(float(cf["l_opt"] - w2["l_opt"])) <= 1e-13 * float(w2["l_opt"])


@pytest.mark.parametrize("affine", [True, False])
def test_gain_term_against_central_differences(affine):
    """Gain term of the latent ℓ_opt on a nonlinear model: ∂τ̂/∂z at z + e (off the manifold)
    and ∂φ̂/∂y at (z + e, h(x)) by central differences in float64, against P̂⁻¹CᵀR⁻¹ at
    x̂ = τ̂(z + e); the closed-form ∂φ̂/∂y of the training path gives the same value."""
    sysm = systems.van_der_pol()
    ts = sysm.to_torch()
    model = _smoke_model(sysm, affine=affine, seed=3)
    g = torch.Generator().manual_seed(4)
    x = uniform_points(12, sysm.domain, g, D64)
    e = sample_ball(12, 4, 0.1, g)
    S = np.array([[2.0, 0.3], [0.3, 1.5]])
    R_inv = torch.tensor([[2.0]], dtype=D64)
    mats = model.phi.matrices()
    phi = lambda z, y: model.phi.apply(mats, z, y)  # noqa: E731
    args = (model.T, model.tau, phi, ts.f, ts.h, ts.A, ts.C, ConstInfo(S), R_inv, x, e)
    out = kkl_losses(*args, l_opt="latent", with_diagnostics=True, y_radius=0.3)
    cf = kkl_losses(*args, l_opt="latent", with_diagnostics=True, y_radius=0.3,
                    phi_jac_y=lambda z, y: model.phi.apply_jac_y(mats, z, y))
    out, cf = ({k: v.detach() for k, v in d.items()} for d in (out, cf))
    with torch.no_grad():
        zp = model.T(x) + e
        yx = ts.h(x)
        xh = model.tau(zp)
        eps = 1e-5
        Jt = torch.stack([(model.tau(zp + eps * u) - model.tau(zp - eps * u)) / (2 * eps)
                          for u in torch.eye(4, dtype=D64)], -1)
        Jy = ((phi(zp, yx + eps) - phi(zp, yx - eps)) / (2 * eps)).unsqueeze(-1)
        K = torch.as_tensor(S) @ ts.C(xh).transpose(-1, -2) @ R_inv
    ref = float(((Jt @ Jy - K) ** 2).sum((-2, -1)).mean())
    assert abs(float(out["gain_num"]) - ref) <= 1e-8 * ref
    assert abs(float(out["l_gain"]) - 0.3 ** 2 / 3 * ref) <= 1e-8 * ref
    assert abs(float(cf["l_opt"]) - float(out["l_opt"])) <= 1e-12 * float(out["l_opt"])
    # at z = T̂(x̂) instead of z + e the value differs (the term is taken off the manifold)
    with torch.no_grad():
        z0 = model.T(xh)
    Jt0 = torch.func.vmap(torch.func.jacrev(model.tau))(z0).detach()
    on = float(((Jt0 @ Jy - K) ** 2).sum((-2, -1)).mean())
    assert abs(on - ref) > 1e-4 * ref


def test_pde_state_against_central_differences_and_invariant_to_the_scale_of_z():
    """ℓ_pde in the state's units on a nonlinear model: ∂T̂/∂x f and ∂τ̂/∂z(T̂(x)) by central
    differences in float64 give the same mean |∂τ̂/∂z r_pde|²; rescaling the latent state
    (T̂ → c T̂, τ̂ → τ̂(·/c), φ̂ → c φ̂(·/c, y), the same observer) scales ℓ_pde by c² and
    leaves ℓ_pde_state as it is."""
    sysm = systems.van_der_pol()
    ts = sysm.to_torch()
    model = _smoke_model(sysm, seed=5)
    g = torch.Generator().manual_seed(6)
    x = uniform_points(15, sysm.domain, g, D64)
    e = sample_ball(15, 4, 0.1, g)
    mats = model.phi.matrices()
    phi = lambda z, y: model.phi.apply(mats, z, y)  # noqa: E731
    info, R_inv = ConstInfo(np.eye(2)), torch.tensor([[1.0]], dtype=D64)

    def losses(T, tau, ph):
        return {k: float(v.detach()) for k, v in kkl_losses(
            T, tau, ph, ts.f, ts.h, ts.A, ts.C, info, R_inv, x, e, l_opt=None,
            pde_state=True).items()}
    out = losses(model.T, model.tau, phi)
    with torch.no_grad():
        eps = 1e-5
        fx, z = ts.f(x), model.T(x)
        dTf = (model.T(x + eps * fx) - model.T(x - eps * fx)) / (2 * eps)
        r = dTf - phi(z, ts.h(x))
        Jt = torch.stack([(model.tau(z + eps * u) - model.tau(z - eps * u)) / (2 * eps)
                          for u in torch.eye(4, dtype=D64)], -1)
        ref = float(((Jt @ r.unsqueeze(-1)).squeeze(-1) ** 2).sum(-1).mean())
        ref_pde = float((r ** 2).sum(-1).mean())
    assert ref > 1e-3
    assert abs(out["l_pde_state"] - ref) <= 1e-8 * ref
    assert abs(out["l_pde"] - ref_pde) <= 1e-8 * ref_pde
    c = 7.0
    scaled = losses(lambda s: c * model.T(s), lambda w: model.tau(w / c),
                    lambda w, y: c * phi(w / c, y))
    assert abs(scaled["l_pde"] - c ** 2 * out["l_pde"]) <= 1e-12 * c ** 2 * out["l_pde"]
    assert abs(scaled["l_pde_state"] - out["l_pde_state"]) <= 1e-12 * out["l_pde_state"]
    # without the flag (and without diagnostics) nothing extra is computed
    plain = kkl_losses(model.T, model.tau, phi, ts.f, ts.h, ts.A, ts.C, info, R_inv, x, e,
                       l_opt=None)
    assert "l_pde_state" not in plain


def test_w_pde_state_enters_the_training_objective(monkeypatch):
    """``w_pde_state`` > 0 asks every Adam step for ℓ_pde_state and adds it with its weight
    (the rows of the LM polish: tests/test_kkl_polish.py); 0 leaves the loss as it was."""
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    real, seen = objective.kkl_losses, []

    def spy(*a, **k):
        out = real(*a, **k)
        seen.append((k.get("pde_state"), "l_pde_state" in out))
        return out
    monkeypatch.setattr(objective, "kkl_losses", spy)
    cfg = {"iters": 3, "lm_steps": 0, "val_every": 3, "ckpt_every": 3}
    for w in (0.0, 2.5):
        seen.clear()
        _, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                              seed=1, progress=False, options=dict(cfg, w_pde_state=w))
        steps = [s for s in seen if s[0] is not None]
        assert len(steps) >= 3 and all(s == (w > 0, w > 0) for s in steps[:3])
        assert m["l_pde_state"] > 0  # reported whatever the weight
    spec = dict(PRESETS["smoke"], w_pde_state=2.5)
    metrics = {"l_pde": 1.0, "l_inv": 2.0, "l_opt": 4.0, "l_pde_state": 8.0}
    assert kkl.selection_loss(metrics, spec, "kkl_contract") == pytest.approx(1.0 + 2.0 + 2.5 * 8.0)
    assert kkl.selection_loss(metrics, PRESETS["smoke"], "kkl_contract") == pytest.approx(3.0)
    with pytest.raises(ConfigError, match="w_pde_state"):
        train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                       progress=False, options={"w_pde_state": -1.0})


def test_observer_simulate_is_rk4_with_linear_interpolation_and_causal():
    """x̂(t_0) = τ̂(T̂(x̂_0)); the step t_k → t_{k+1} is RK4 of ż = φ̂(z, y(t)) with y linear
    from y_k to y_{k+1} (stages at y_k, the midpoint twice, y_{k+1}); one estimate per
    sample, that at t_k from y_0 … y_k: independent of y_{k+1}, … and moved by y_k (no lag
    of a held sample)."""
    sysm = systems.van_der_pol()
    model = _smoke_model(sysm, affine=False)
    obs = KKLObserver(model, "kkl_opt", system=sysm)
    g = torch.Generator().manual_seed(1)
    y = torch.randn(3, 20, 1, generator=g, dtype=D64)
    x0 = uniform_points(3, sysm.domain, g, D64)
    dt = 0.01
    xh = obs.simulate(y, x0, dt)
    assert xh.shape == (3, 20, 2)
    # manual RK4, z0 = T̂(x̂0)
    with torch.no_grad():
        z = model.T(x0)
        ref = [model.tau(z)]
        for k in range(19):
            ya, yb = y[:, k], y[:, k + 1]
            ym = 0.5 * (ya + yb)
            k1 = model.phi(z, ya)
            k2 = model.phi(z + 0.5 * dt * k1, ym)
            k3 = model.phi(z + 0.5 * dt * k2, ym)
            k4 = model.phi(z + dt * k3, yb)
            z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            ref.append(model.tau(z))
        # the zero-order hold of y_k (the scheme of protocol version 1) is another trajectory
        zh = model.T(x0)
        for k in range(19):
            zh = rk4_step(model.phi, zh, y[:, k], dt)
        xh_held = model.tau(zh)
    assert torch.allclose(xh, torch.stack(ref, 1), atol=1e-13, rtol=0)
    assert float((xh_held - xh[:, -1]).abs().min()) > 1e-4
    assert torch.allclose(xh[:, 0], model.tau(model.T(x0)).detach(), atol=1e-14, rtol=0)
    # x̂(t_k) depends on y_0..y_k only, and y_j moves x̂(t_j) at once
    for j in (0, 1, 10, 19):
        y2 = y.clone()
        y2[:, j:] += 5.0
        xh2 = obs.simulate(y2, x0, dt)
        assert torch.equal(xh[:, :j], xh2[:, :j]), j
        if j:
            assert float((xh[:, j] - xh2[:, j]).abs().min()) > 1e-6, j
        else:  # x̂(t_0) is the initial guess's, whatever y_0
            assert torch.equal(xh[:, 0], xh2[:, 0])
            assert float((xh[:, 1] - xh2[:, 1]).abs().min()) > 1e-6
    zz = obs.simulate_latent(y, model.T(x0).detach(), dt)
    assert zz.shape == (3, 20, obs.nz)
    assert torch.allclose(model.tau(zz).detach(), xh, atol=1e-13, rtol=0)
    one = obs.simulate(y[:, :1], x0, dt)          # a single sample: the initial estimate
    assert one.shape == (3, 1, 2)
    assert torch.allclose(one[:, 0], xh[:, 0], atol=1e-14, rtol=0)
    with pytest.raises(DataError):
        obs.simulate(y[:, :, 0], x0, dt)
    with pytest.raises(DataError):
        obs.simulate(y, x0[:2], dt)
    with pytest.raises(DataError, match="N >= 1"):
        obs.simulate(y[:, :0], x0, dt)


def _lmi_max_eig(phi, P, rate, z, y, h=1e-6):
    """max eig of P J + JᵀP + 2·rate·P at each (z, y), J = ∂φ/∂z by central differences of the
    module's forward (independent of the construction and of the closed-form Jacobians)."""
    with torch.no_grad():
        J = torch.stack([(phi(z + h * u, y) - phi(z - h * u, y)) / (2 * h)
                         for u in torch.eye(z.shape[1], dtype=z.dtype)], -1)
    M = P @ J + J.transpose(-1, -2) @ P + 2 * rate * P
    return torch.linalg.eigvalsh(0.5 * (M + M.transpose(-1, -2)))[:, -1], J


def test_train_smoke_all_variants_metrics_and_certificate(tmp_path):
    """Every variant trains; the certificate (P, rate) reported in the metrics holds for the
    trained latent dynamics: the LMI P ∂φ/∂z + ∂φ/∂zᵀ P ⪯ −2·rate·P (NodeREN: ⪯ −εI) at random
    (z, y) with a finite-difference Jacobian — also after random changes of every NodeREN
    parameter (the certificate holds by construction for all parameter values) — and two
    latent trajectories with the same y approach each other at least as e^{−rate t} in the
    P-norm."""
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    g = torch.Generator().manual_seed(7)
    for variant, spec in VARIANTS.items():
        obs, m = train_observer(sysm, info, 1.0, 1.0, variant=variant, preset="smoke",
                                progress=False)
        assert obs.name == variant
        for k in ("l_pde", "l_inv", "l_opt", "l_opt_rel", "contraction_rate", "train_seconds"):
            assert np.isfinite(m[k]), (variant, k)
        P, _ = obs.certificate()
        rate = m["contraction_rate"]
        z = 3 * torch.randn(200, obs.nz, generator=g, dtype=D64)
        y = 3 * torch.randn(200, 1, generator=g, dtype=D64)
        phi = obs.model.phi
        # central differences: error ~ 1e-10 relative to ‖J‖, far below the margins tested
        lam, J = _lmi_max_eig(phi, P, rate, z, y)
        tol = 1e-7 * float(torch.linalg.matrix_norm(P, ord=2)) * \
            float(torch.linalg.matrix_norm(J, ord=2).max())
        if spec["latent"] == "noderen":
            assert rate >= PRESETS["smoke"]["rate"]  # at least the rate the preset asks for
            eps = PRESETS["smoke"]["eps"]
            assert float(lam.max()) <= -eps + tol, (variant, float(lam.max()))
            pert = copy.deepcopy(phi)
            with torch.no_grad():
                for prm in pert.parameters():
                    prm.add_(torch.randn(prm.shape, generator=g, dtype=D64)
                             * (1 + prm.abs().max()))
            Pp, rp = pert.certificate()
            lam_p, Jp = _lmi_max_eig(pert, Pp, rp, z, y)
            tol_p = 1e-7 * float(torch.linalg.matrix_norm(Pp, ord=2)) * \
                float(torch.linalg.matrix_norm(Jp, ord=2).max())
            assert float(lam_p.max()) <= -eps + tol_p
        else:  # linear latent: (I, −max Re pole), tight on the slowest block
            assert rate > 0 and float(lam.max()) <= tol
        # two trajectories of the trained latent dynamics driven by the same y
        dt, N = 0.01, 500
        ts = dt * torch.arange(N, dtype=D64)
        yk = (1.5 * torch.sin(1.3 * ts) + 0.5 * torch.cos(4.0 * ts)).reshape(1, N, 1)
        za, zb = (obs.simulate_latent(yk.expand(3, N, 1), 2 * torch.randn(3, obs.nz, generator=g,
                                                                          dtype=D64), dt)
                  for _ in range(2))
        assert za.shape == (3, N, obs.nz)      # one latent state per sample, z(t_0) = z_0
        d = torch.einsum("bki,ij,bkj->bk", za - zb, P, za - zb).sqrt()
        t = ts
        assert torch.all(d <= d[:, :1] * torch.exp(-rate * t) * (1 + 1e-8)), variant
    with pytest.raises(ConfigError):
        train_observer(sysm, info, 1.0, 1.0, variant="nope", preset="smoke")
    with pytest.raises(ConfigError):
        train_observer(sysm, info, 1.0, -1.0, variant="kkl_opt", preset="smoke")
    with pytest.raises(ConfigError):
        train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset="huge")
    with pytest.raises(ConfigError):
        train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset="smoke",
                       options={"no_such_option": 1})


def test_training_reduces_losses_and_seed_reproducible():
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    cfg = {"iters": 60, "val_every": 60}
    _, m1 = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset="smoke", seed=3,
                           progress=False, options=cfg)
    _, m2 = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset="smoke", seed=3,
                           progress=False, options=cfg)
    for k in ("l_pde", "l_inv", "l_opt", "l_opt_rel"):
        assert m1[k] == m2[k]
    _, m0 = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset="smoke", seed=3,
                           progress=False, options={"iters": 1, "val_every": 1})
    total = lambda m: m["l_pde"] + m["l_inv"] + m["l_opt"]  # noqa: E731
    assert total(m1) < 0.7 * total(m0)


def test_checkpoint_roundtrip_resume_and_refusals(tmp_path, monkeypatch):
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    a, b = tmp_path / "a", tmp_path / "b"
    obs_a, m_a = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                                out=a, progress=False)
    assert (a / "observer_kkl_opt_latent.pt").is_file()
    assert (a / "stage2_kkl_opt_latent.json").is_file()
    # interrupted run: the loss raises after 20 calls; the checkpoint of iteration 15 survives
    calls = {"n": 0}
    real = objective.kkl_losses

    def flaky(*args, **kw):
        calls["n"] += 1
        if calls["n"] > 20:
            raise KeyboardInterrupt
        return real(*args, **kw)
    monkeypatch.setattr(objective, "kkl_losses", flaky)
    with pytest.raises(KeyboardInterrupt):
        train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke", out=b,
                       progress=False)
    from kkl_casadi import storage as _io
    meta, st = _io.load_checkpoint(b / "observer_kkl_opt_latent.pt", "kkl_observer")
    assert st["iteration"] == 15 and meta["done"] is False
    calls["n"] = -10_000  # count the calls of the resumed run

    def counting(*args, **kw):
        calls["n"] += 1
        return real(*args, **kw)
    monkeypatch.setattr(objective, "kkl_losses", counting)
    obs_b, m_b = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                                out=b, progress=False)
    assert calls["n"] + 10_000 == 15 + 1 + 1  # 15 iterations, validation at 30, final
    # (the LM polish's rows do not call kkl_losses)
    monkeypatch.setattr(objective, "kkl_losses", real)
    sa, sb = obs_a.model.state_dict(), obs_b.model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert m_a["l_opt"] == m_b["l_opt"]
    # reload: same trajectories bit for bit
    obs_l = load_observer(a / "observer_kkl_opt_latent.pt", sysm)
    y = torch.randn(2, 15, 1, dtype=D64)
    x0 = torch.randn(2, 2, dtype=D64)
    assert torch.equal(obs_l.simulate(y, x0, 0.01), obs_a.simulate(y, x0, 0.01))
    assert obs_l.name == "kkl_opt_latent"
    assert torch.allclose(obs_l.psi_kkl(x0), obs_a.psi_kkl(x0), atol=0, rtol=0)
    assert load_observer(a, sysm, variant="kkl_opt_latent").name == "kkl_opt_latent"
    # completed checkpoint: returned without training again
    _, m_again = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                                out=a, progress=False)
    assert m_again["train_seconds"] == pytest.approx(m_a["train_seconds"])
    # refusals: other system, other R, other P̂⁻¹, foreign kind, directory without variant
    with pytest.raises(CheckpointError):
        load_observer(a / "observer_kkl_opt_latent.pt", systems.reverse_duffing())
    with pytest.raises(CheckpointError):
        train_observer(sysm, info, 1.0, 0.01, variant="kkl_opt_latent", preset="smoke", out=a,
                       progress=False)
    with pytest.raises(CheckpointError):
        train_observer(sysm, ConstInfo(2 * np.eye(2)), 1.0, 1.0, variant="kkl_opt_latent",
                       preset="smoke", out=a, progress=False)
    _io.save_checkpoint(tmp_path / "other.pt", "info_inv", {"x": 1}, {})
    with pytest.raises(CheckpointError):
        load_observer(tmp_path / "other.pt")
    with pytest.raises(CheckpointError):
        load_observer(a)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_observer(tmp_path / "junk.pt")


def _oscillator(domain_hi=2.0):
    """Harmonic oscillator x₁' = x₂, x₂' = −x₁: |x| is conserved along its trajectories."""
    return oscillator(domain_hi)


def test_trajectory_samples_lie_on_the_plants_orbits():
    """Samples along trajectories: on the oscillator's unit circle (|x| = 1 to RK4's error),
    spread around it, and replaced by domain samples where the orbit leaves the domain."""
    sysm = _oscillator()
    g = torch.Generator().manual_seed(3)
    pts = trajectory_points(sysm, 500, 30.0, g)
    assert pts.shape == (500, 2) and pts.dtype == D64
    r = pts.norm(dim=-1)
    assert torch.all((r - 1).abs() < 2e-3)            # init box: |x₀| within 1e-3·√2 of 1
    ang = torch.atan2(pts[:, 1], pts[:, 0])
    counts = torch.histc(ang, bins=8, min=-np.pi, max=np.pi)
    assert counts.min() > 30                          # all of the circle is visited
    cut = _oscillator(domain_hi=0.5)                  # the orbit leaves x₁ ≤ 0.5
    pts = trajectory_points(cut, 500, 30.0, torch.Generator().manual_seed(3))
    lo, hi = (torch.as_tensor(b, dtype=D64) for b in cut.domain)
    assert torch.all((pts >= lo) & (pts <= hi))
    on = ((pts.norm(dim=-1) - 1).abs() < 2e-3)
    assert 0.3 < on.double().mean() < 0.95            # the rest: uniform replacements


def test_trajectory_samples_in_arc_length_follow_the_closed_form():
    """x' = −x from x₀ = 1 over 5 s: states drawn uniformly in time have the CDF
    1 + ln(x)/5 on [e⁻⁵, 1]; drawn uniformly in arc length (speed |x|) they are uniform there.
    ``speed_share`` 0.5 takes the last half of each trajectory's states in arc length."""
    from scipy import stats
    x = ca.SX.sym("x", 1)
    decay = systems.SymbolicSystem(x, -x, x, domain=([-0.5], [1.5]), name="decay",
                                   init_box=([1.0], [1.0 + 1e-12]))
    lo = np.exp(-5.0)
    uniform = stats.uniform(loc=lo, scale=1.0 - lo).cdf

    def log_uniform(v):
        return np.clip(1.0 + np.log(np.clip(v, lo, 1.0)) / 5.0, 0.0, 1.0)

    def ks(v, cdf):
        return stats.kstest(v.numpy().ravel(), cdf).statistic

    gen = torch.Generator().manual_seed(1)
    arc = trajectory_points(decay, 4000, 5.0, gen, speed_share=1.0)
    time = trajectory_points(decay, 4000, 5.0, torch.Generator().manual_seed(1))
    assert ks(arc, uniform) < 0.04 and ks(arc, log_uniform) > 0.3
    assert ks(time, log_uniform) < 0.04 and ks(time, uniform) > 0.3
    mix = trajectory_points(decay, 4000, 5.0, gen, speed_share=0.5).reshape(-1, 50)
    assert ks(mix[:, :25], log_uniform) < 0.05 and ks(mix[:, 25:], uniform) < 0.05
    assert torch.equal(time, trajectory_points(decay, 4000, 5.0,
                                               torch.Generator().manual_seed(1),
                                               speed_share=0.0))
    still = systems.SymbolicSystem(x, 0 * x, x, domain=([-0.5], [1.5]), name="still",
                                   init_box=([0.2], [0.8]))     # at rest: uniform in time
    pts = trajectory_points(still, 100, 1.0, torch.Generator().manual_seed(2), speed_share=1.0)
    a, b = torch.tensor([0.2], dtype=D64), torch.tensor([0.8], dtype=D64)
    x0 = a + (b - a) * torch.rand(2, 1, generator=torch.Generator().manual_seed(2), dtype=D64)
    assert torch.equal(pts[:50], x0[0].expand(50, 1)) and torch.equal(pts[50:],
                                                                      x0[1].expand(50, 1))
    with pytest.raises(ConfigError, match="traj_speed"):
        resolve_stage2_options("smoke", {"traj_speed": 1.5})


def test_traj_fraction_sets_the_share_and_zero_keeps_uniform_draws():
    sysm = _oscillator()
    cfg0 = resolve_stage2_options("smoke", None)
    tr0, va0 = kkl_run.draw_samples(sysm, cfg0, torch.Generator().manual_seed(5), D64)
    g = torch.Generator().manual_seed(5)                # the plain uniform draws, by hand
    lo, hi = (torch.as_tensor(b, dtype=D64) for b in sysm.domain)
    ref = lo + (hi - lo) * torch.rand(cfg0["n_train"], 2, generator=g, dtype=D64)
    assert torch.equal(tr0, ref)
    cfg = resolve_stage2_options("smoke", {"traj_fraction": 0.25})
    tr, va = kkl_run.draw_samples(sysm, cfg, torch.Generator().manual_seed(5), D64)
    for xs, n in ((tr, cfg["n_train"]), (va, cfg["n_val"])):
        on = (xs.norm(dim=-1) - 1).abs() < 2e-3
        m = round(0.25 * n)
        assert on[:m].all() and on[m:].double().mean() < 0.1
    assert torch.equal(tr[round(0.25 * cfg["n_train"]):], tr0[round(0.25 * cfg["n_train"]):])
    for bad in ({"traj_fraction": 1.5}, {"traj_fraction": -0.1}, {"traj_horizon": 0}):
        with pytest.raises(ConfigError, match="traj_"):
            resolve_stage2_options("smoke", bad)
    forced = systems.get_system("forced_vdp")
    with pytest.raises(ConfigError, match="autonomous"):
        kkl_run.draw_samples(forced, cfg, torch.Generator().manual_seed(0), D64)


def test_checkpoint_from_before_an_added_option_resumes(tmp_path):
    """A checkpoint written before ``traj_fraction`` existed has no such key: it resumes when
    the option keeps its default and is refused, naming the option, when it does not."""
    from kkl_casadi import storage as _io
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    _, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                          out=tmp_path, progress=False)
    path = tmp_path / "observer_kkl_contract.pt"
    meta, st = _io.load_checkpoint(path, "kkl_observer")
    for k in ADDED_OPTIONS:
        del meta["config"][k]
    _io.save_checkpoint(path, "kkl_observer", meta, st)
    _, m2 = train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                           out=tmp_path, progress=False)
    assert m2["train_seconds"] == pytest.approx(m["train_seconds"])
    with pytest.raises(CheckpointError, match="traj_fraction"):
        train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                       out=tmp_path, progress=False, options={"traj_fraction": 0.5})


def test_plant_stage2_options_sit_between_preset_and_config(tmp_path):
    """SymbolicSystem(stage2_options=...) overrides the preset; an explicit config overrides
    the plant; both reach the checkpoint's recorded options (and the data drawn)."""
    base = _oscillator()
    own = systems.SymbolicSystem(base.x, base.f_expr, base.h_expr, domain=base.domain,
                                 init_box=base.init_box, name="oscillator",
                                 stage2_options={"traj_fraction": 0.5, "iters": 4})
    assert own.fingerprint == base.fingerprint      # a training default, not the model
    info = ConstInfo(np.eye(2))
    obs, _ = train_observer(own, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            out=tmp_path / "a", progress=False)
    cfg = obs.meta["config"]
    assert (cfg["traj_fraction"], cfg["iters"], cfg["n_train"]) == \
        (0.5, 4, PRESETS["smoke"]["n_train"])
    obs, _ = train_observer(own, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            out=tmp_path / "b", progress=False, options={"traj_fraction": 0.0})
    assert (obs.meta["config"]["traj_fraction"], obs.meta["config"]["iters"]) == (0.0, 4)
    u = systems.get_system("forced_vdp")
    fz = systems.SymbolicSystem(u.x, u.f_expr, u.h_expr, u=u.u, input_domain=u.input_domain,
                                domain=u.domain, name="f", stage2_options={"iters": 3}
                                ).frozen([0.0])
    assert fz.stage2_options == {"iters": 3}


def _same_state(a: nn.Module, b: nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_restarts_keep_the_lowest_validation_objective(tmp_path):
    """``restarts = 3`` with ``restart_select = "loss"`` trains from ``restart_seed(seed, r)``
    (r = 0 is the plain training) and keeps, bit for bit, the restart whose ℓ_pde + ℓ_inv +
    ℓ_opt on the run's own validation points is lowest; the losses are recomputed here from
    separate trainings."""
    from kkl_casadi import storage as _io
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    obs, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                            seed=5, out=tmp_path, progress=False,
                            options={"restarts": 3, "restart_select": "loss"})
    cfg = resolve_stage2_options("smoke", {})
    x_val = kkl_run.draw_samples(sysm, cfg, generator(5), D64)[1]
    losses, singles = [], []
    for r in range(3):
        o, _ = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                              seed=kkl.restart_seed(5, r), progress=False)
        v = kkl.evaluate_losses(o, info, 1.0, x_val, radius=cfg["radius"], seed=5)
        losses.append(v["l_pde"] + v["l_inv"] + v["l_opt"])
        singles.append(o)
    best = int(np.argmin(losses))
    assert len(set(losses)) == 3                      # three different trainings
    assert m["restart"]["chosen"] == best
    assert m["restart"]["seeds"] == [5] + [kkl.restart_seed(5, r) for r in (1, 2)]
    assert np.allclose(m["restart"]["score"], losses, rtol=1e-12, atol=0)
    assert m["restart"]["select"] == "loss"
    assert _same_state(obs.model, singles[best].model)
    # restart 0 is the plain training with the run's seed; every restart stays on disk
    _, st0 = _io.load_checkpoint(tmp_path / "restarts_kkl_opt_latent" / "r0" /
                                 "observer_kkl_opt_latent.pt", "kkl_observer")
    plain, _ = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                              seed=5, progress=False)
    assert all(torch.equal(st0["model"][k], v) for k, v in plain.model.state_dict().items())
    assert len(set(m["restart"]["seeds"])) == 3 and min(m["restart"]["seeds"]) >= 0


def test_restarts_by_trajectories_keep_the_lowest_validation_rmse():
    """The default choice: Test-M RMSE on validation trajectories drawn with
    ``validation_seed(seed)`` (never the run seed, which draws the test trajectories),
    recomputed here with the evaluation protocol on separately trained observers."""
    from kkl_casadi.evaluation.metrics import evaluate_observers
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    obs, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke", seed=2,
                            progress=False, options={"restarts": 2, "restart_traj": 8})
    vs = kkl.validation_seed(2)
    assert vs not in (0, 1, 2, 3) and vs == kkl.validation_seed(2) != kkl.validation_seed(3)
    singles = [train_observer(sysm, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                              seed=kkl.restart_seed(2, r), progress=False)[0] for r in (0, 1)]
    e = evaluate_observers(sysm, {f"r{r}": o for r, o in enumerate(singles)}, test="M",
                           n_traj=8, seed=vs, progress=False).block["M"]
    rmse = [e["r0"]["rmse"], e["r1"]["rmse"]]
    div = [e["r0"]["diverged"], e["r1"]["diverged"]]
    assert m["restart"]["select"] == "trajectories"
    assert np.allclose(m["restart"]["score"], rmse, rtol=1e-12, atol=0)
    assert m["restart"]["diverged"] == div
    assert m["restart"]["chosen"] == min((0, 1), key=lambda r: (div[r], rmse[r]))
    assert rmse[0] != rmse[1]
    assert _same_state(obs.model, singles[m["restart"]["chosen"]].model)


def test_restarts_resume_from_their_checkpoints(tmp_path):
    """A finished restart run is returned as it is; with its final checkpoint removed, the
    kept restarts are reloaded (nothing retrained) and give the same observer."""
    sysm = systems.van_der_pol()
    info = ConstInfo(np.eye(2))
    kw = dict(variant="kkl_contract", preset="smoke", seed=1, out=tmp_path, progress=False,
              options={"restarts": 2, "restart_traj": 8})
    obs, m = train_observer(sysm, info, 1.0, 1.0, **kw)
    obs2, m2 = train_observer(sysm, info, 1.0, 1.0, **kw)
    assert m2 == m and _same_state(obs.model, obs2.model)
    (tmp_path / "observer_kkl_contract.pt").unlink()
    obs3, m3 = train_observer(sysm, info, 1.0, 1.0, **kw)
    assert _same_state(obs.model, obs3.model)
    assert m3["restart"] == m["restart"] and m3["train_seconds"] == m["train_seconds"]


@pytest.mark.parametrize("key, bad", [("restarts", 0), ("restarts", 1.5), ("restarts", True),
                                      ("restarts", -2), ("restart_traj", 0),
                                      ("restart_select", "rmse"), ("restart_select", None)])
def test_restart_options_are_checked(key, bad):
    with pytest.raises(ConfigError, match=key):
        resolve_stage2_options("smoke", {key: bad})
