"""The learning stages with known inputs: P̂⁻¹(x, u) with the input frozen (stage 1), the
P̂⁻¹-gain observer with u, and the KKL observer ż = φ̂(z, y, u) (stage 2), each against the
frozen CasADi system, a closed form or numpy."""

import math

import casadi as ca
import numpy as np
import pytest
import torch
from scipy import linalg

from kkl_casadi import SymbolicSystem
from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.evaluation.baselines import PGain
from kkl_casadi.evaluation.inputs import Multisine
from kkl_casadi.kkl import PRESETS, build_model, load_observer, train_observer
from kkl_casadi.kkl.losses import bind_input, kkl_residuals, sample_ball
from kkl_casadi.kkl.noderen import LinearLatent
from kkl_casadi.riccati import ConstantInfoInv, train_info_inv
from kkl_casadi.riccati.network import InfoInvNet
from kkl_casadi.riccati.pdre import pdre_residual
from kkl_casadi.seeding import generator
from kkl_casadi.riccati.view import FrozenInputView, joint_domain

D64 = torch.float64
A = np.array([[0.0, 1.0], [-2.0, -0.3]])
B = np.array([[0.0], [1.5]])
C = np.array([[1.0, 0.5]])


def _driven_linear(u_box=([-1.0], [1.0])):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    return SymbolicSystem(x, f, ca.mtimes(ca.DM(C), x), u=u, input_domain=u_box,
                          domain=([-5.0, -5.0], [5.0, 5.0]), name="driven_linear")


def _driven_nonlinear():
    """u enters f nonlinearly and the output too: every place where u is bound is exercised."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.vertcat(x[1], (1 - x[0] ** 2) * x[1] - x[0] + u + 0.2 * u ** 2 * x[0])
    h = x[0] + 0.3 * u * x[1]
    return SymbolicSystem(x, f, h, u=u, input_domain=([-1.0], [2.0]),
                          domain=([-3.0, -4.0], [3.0, 4.0]), name="driven_nonlinear")


def _joint_points(sysm, u_values, n_per, seed=0):
    """``n_per`` random states per input value, as joint points (x, u)."""
    g = generator(seed)
    lo, hi = (torch.as_tensor(b) for b in sysm.domain)
    xs = lo + (hi - lo) * torch.rand(len(u_values) * n_per, sysm.nx, generator=g, dtype=D64)
    us = torch.as_tensor(np.repeat(np.asarray(u_values, float), n_per)[:, None])
    return torch.cat([xs, us], -1)


def _random_info(sysm, seed=0):
    lo, hi = joint_domain(sysm)
    net = InfoInvNet(sysm.nx, (lo, hi), hidden=(8, 8), n_in=sysm.nx + sysm.nu)
    g = generator(seed)
    with torch.no_grad():  # away from the reference: a P̂⁻¹ that varies with x and u
        for p in net.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g, dtype=D64))
    return net


# ---- stage 1 ---------------------------------------------------------------------------

def _rk4_linear_y(rhs, x, ya, ye, uk, dt):
    """One hand-written RK4 step of ``x' = rhs(x, y(t), u_k)``: y linear from ``ya`` to ``ye``
    over the step, the input ``uk`` held (the scheme of docs/design.md, written out)."""
    ym = 0.5 * (ya + ye)
    k1 = rhs(x, ya, uk)
    k2 = rhs(x + dt / 2 * k1, ym, uk)
    k3 = rhs(x + dt / 2 * k2, ym, uk)
    k4 = rhs(x + dt * k3, ye, uk)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

def test_pdre_residual_with_inputs_is_the_frozen_systems():
    """ϱ at a joint point (x, u0) is eq:P_residual of the CasADi system frozen at u0 (f, h
    substituted symbolically), with P̂⁻¹(·, u0) differentiated by torch.func.jvp."""
    sysm = _driven_nonlinear()
    net = _random_info(sysm)
    Q, R = np.diag([0.5, 2.0]), np.array([[0.3]])
    u_values = [-0.7, 0.4, 1.9]
    xi = _joint_points(sysm, u_values, 7)
    rho = pdre_residual(net, FrozenInputView(sysm), xi, Q, R)
    assert rho.shape == (21, 2, 2)
    for k, u0 in enumerate(u_values):
        fs = sysm.frozen([u0]).to_torch()
        ub = torch.full((7, 1), u0, dtype=D64)
        ref = pdre_residual(lambda x, ub=ub: net(torch.cat([x, ub[:x.shape[0]]], -1)), fs,
                            xi[7 * k:7 * (k + 1), :2], Q, R)
        torch.testing.assert_close(rho[7 * k:7 * (k + 1)], ref, rtol=0, atol=1e-12)
    assert float(rho.detach().abs().max()) > 1e-2  # a random P̂⁻¹: not a vanishing comparison


def test_stage1_with_inputs_anchors_at_the_centre_inputs_equilibrium():
    """Driven linear plant, U = [0.5, 1.5]: the equilibrium at the centre input u_c = 1 is
    x_e = −A⁻¹B u_c, its ARE solution python-control's; the anchored network equals it."""
    import control
    sysm = _driven_linear(([0.5], [1.5]))
    Q, R = np.eye(2), np.array([[0.5]])
    info, m = train_info_inv(sysm, Q, R, preset="smoke", seed=0, progress=False,
                         options={"epochs": 2})
    xe = -np.linalg.solve(A, B @ [1.0])
    np.testing.assert_allclose(m["equilibrium"], [*xe, 1.0], rtol=0, atol=1e-10)
    _, S, _ = control.lqe(A, np.eye(2), C, Q, R)
    rec = m["equilibria"][0]
    np.testing.assert_allclose(rec["S"], S, rtol=1e-9, atol=0)
    assert m["equilibrium_are_rel_err"] < 1e-12
    assert info.n_in == 3 and info.config()["n_in"] == 3
    with pytest.raises(DataError, match="joint point"):
        info(torch.zeros(4, 2, dtype=D64))
    for key in ("pdre_residual_rel", "lambda_min_pinv"):
        assert math.isfinite(m[key])


# ---- the P̂⁻¹-gain observer with u ---------------------------------------------------------
def test_pgain_with_inputs_is_the_rk4_of_its_ode():
    """x̂' = Ax̂ + Bu + P(u) Cᵀ R⁻¹ (y − Cx̂), P(u) = S (1 + u²) a gain of the joint point:
    numpy RK4 of the same ODE with u_k held over [t_k, t_{k+1}] (in the drift and the gain)
    and y linear from y_k to y_{k+1}; one estimate per sample, x̂(t_0) = x̂_0."""
    sysm, dt = _driven_linear(), 0.02
    S = np.array([[1.2, 0.3], [0.3, 0.8]])
    R = np.array([[0.4]])
    St = torch.as_tensor(S)

    def gain(xi):
        assert xi.shape[-1] == 3   # the joint point (x, u)
        return St * (1 + xi[..., 2:3, None] ** 2)

    g = generator(1)
    y = torch.randn(2, 40, 1, generator=g, dtype=D64)
    x0 = torch.randn(2, 2, generator=g, dtype=D64)
    u = Multisine().sample(sysm, 2, 40, dt, seed=3)
    xs = PGain(sysm, gain, R).simulate(y, x0, dt, u=u)
    assert xs.shape == (2, 40, 2)
    Ri = np.linalg.inv(R)
    for b in range(2):
        def rhs(x, yk, uk):
            return A @ x + B @ uk + S * (1 + uk[0] ** 2) @ C.T @ Ri @ (yk - C @ x)
        x, ref = x0[b].numpy(), [x0[b].numpy()]
        yb, ub = y[b].numpy(), u[b].numpy()
        for k in range(39):
            x = _rk4_linear_y(rhs, x, yb[k], yb[k + 1], ub[k], dt)
            ref.append(x)
        np.testing.assert_allclose(xs[b].numpy(), np.array(ref), rtol=0, atol=1e-12)
    with pytest.raises(DataError, match="known input"):
        PGain(sysm, gain, R).simulate(y, x0, dt)


# ---- stage 2 ---------------------------------------------------------------------------
def test_linear_oracle_with_inputs_and_what_an_input_blind_kkl_misses():
    """ẋ = Ax + Bu, y = Cx: T = τ = I, φ(z, y, u) = (A − KC)z + Ky + Bu, P̂⁻¹ = S (ARE) give
    ℓ_pde = ℓ_inv = ℓ_opt = 0 at every (x, u); the textbook KKL ż = Dz + Fy (u ignored, T
    from the Sylvester equation) leaves the residual T B u exactly."""
    sysm = _driven_linear()
    Q, R = np.eye(2), np.array([[0.5]])
    S = linalg.solve_continuous_are(A.T, C.T, Q, R)
    K = S @ C.T @ np.linalg.inv(R)
    ts = sysm.to_torch()
    R_inv = torch.as_tensor(np.linalg.inv(R))
    xi = _joint_points(sysm, np.linspace(-1, 1, 5), 8)
    e = sample_ball(40, 2, 0.1, generator(2))

    def res(T, tau, lat):
        mats = lat.matrices()
        b = bind_input(xi, 2, ts, ConstantInfoInv(S), lambda z, v: lat.apply(mats, z, v),
                       lambda z, v: lat.apply_jac(mats, z, v),
                       lambda z, v: lat.apply_jac_y(mats, z, v),
                       latent_input=lambda y, u: torch.cat([y, u], -1))  # U = [−1, 1]
        return kkl_residuals(T, tau, b.phi, b.f, b.h, b.A, b.C, b.info_inv, R_inv, b.x, e,
                             l_opt="latent", with_diagnostics=True, phi_jac=b.phi_jac,
                             phi_jac_y=b.phi_jac_y)

    def affine(M):
        M = torch.as_tensor(np.asarray(M, float))
        return lambda x: x @ M.T

    opt = res(affine(np.eye(2)), affine(np.eye(2)),
              LinearLatent.from_matrices(A - K @ C, np.hstack([K, B])))
    for k in ("pde", "inv", "paper", "latent", "gain"):
        assert float(opt[k].abs().max()) < 1e-12, (k, float(opt[k].abs().max()))
    np.testing.assert_allclose(opt["K"][0].numpy(), K, rtol=0, atol=1e-13)
    lat = LinearLatent(2, 1, poles="bessel", dtype=D64, nu=1)
    assert lat.ny == 2 and float(lat.F[:, 1].abs().max()) == 0.0
    Dm, Fy = lat.D.numpy(), lat.F.numpy()[:, :1]
    T = linalg.solve_sylvester(-Dm, A, Fy @ C)
    blind = res(affine(T), affine(np.linalg.inv(T)), lat)
    ref = xi[:, 2:].numpy() @ (T @ B).T
    np.testing.assert_allclose(blind["pde"].numpy(), ref, rtol=0, atol=1e-12)
    assert np.abs(ref).max() > 0.1


def test_stage2_residuals_with_inputs_are_the_frozen_systems():
    """A random NodeREN observer with input (y, u) and a random P̂⁻¹(x, u): every residual of
    eq:loss_L at (x, u0) equals the one of the CasADi system frozen at u0 with φ̂(·, ·, u0),
    the latter through the generic vmap/jacrev path (no closed-form Jacobians)."""
    sysm = _driven_nonlinear()
    cfg = dict(PRESETS["smoke"], affine_injection=False)
    g = generator(4)
    model = build_model(2, 1, sysm.domain, cfg, "noderen", g,
                        x_ref=torch.zeros(8, 2, dtype=D64), input_domain=sysm.input_domain)
    with torch.no_grad():
        for p in model.phi.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=D64))
    info = _random_info(sysm, seed=5)
    R_inv = torch.as_tensor([[2.0]], dtype=D64)
    mats = model.phi.matrices()
    ap, aj, ajy = model.phi.apply, model.phi.apply_jac, model.phi.apply_jac_y
    u_values = [-0.9, 1.3]
    xi = _joint_points(sysm, u_values, 6, seed=6)
    e = sample_ball(12, model.T.n_out, 0.1, generator(7))
    b = bind_input(xi, 2, sysm.to_torch(), info, lambda z, v: ap(mats, z, v),
                   lambda z, v: aj(mats, z, v), lambda z, v: ajy(mats, z, v),
                   latent_input=model.latent_input)
    got = kkl_residuals(model.T, model.tau, b.phi, b.f, b.h, b.A, b.C, b.info_inv, R_inv,
                        b.x, e, l_opt="latent", with_diagnostics=True, phi_jac=b.phi_jac,
                        phi_jac_y=b.phi_jac_y)
    for k, u0 in enumerate(u_values):
        sl = slice(6 * k, 6 * (k + 1))
        fs = sysm.frozen([u0]).to_torch()
        ubar = torch.as_tensor([(u0 - 0.5) / 1.5], dtype=D64)  # U = [−1, 2]: centre, half-width
        ub = torch.full((6, 1), u0, dtype=D64)
        ref = kkl_residuals(model.T, model.tau,
                            lambda z, y: ap(mats, z, torch.cat([y, ubar.expand(
                                *y.shape[:-1], 1)], -1)),
                            fs.f, fs.h, fs.A, fs.C,
                            lambda x: info(torch.cat([x, ub[:x.shape[0]]], -1)), R_inv,
                            xi[sl, :2], e[sl], l_opt="latent", with_diagnostics=True)
        for key in ("pde", "inv", "paper", "latent", "gain"):
            torch.testing.assert_close(got[key][sl], ref[key], rtol=0, atol=1e-10)
        assert float(ref["latent"].detach().abs().max()) > 1e-3


def test_observer_with_inputs_trains_round_trips_and_checks_u(tmp_path):
    sysm = _driven_nonlinear()
    info, _ = train_info_inv(sysm, 1.0, 1.0, preset="smoke", seed=0, progress=False,
                         options={"epochs": 1})
    obs, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                            seed=0, out=tmp_path, progress=False)
    assert (obs.nu, obs.ny, obs.model.phi.ny) == (1, 1, 2)
    assert all(math.isfinite(m[k]) for k in ("l_pde", "l_inv", "l_opt"))
    dt = 0.01
    g = generator(8)
    y = torch.randn(3, 50, 1, generator=g, dtype=D64)
    x0 = torch.zeros(3, 2, dtype=D64)
    u = Multisine().sample(sysm, 3, 50, dt, seed=1)
    xh = obs.simulate(y, x0, dt, u=u)
    back = load_observer(tmp_path / "observer_kkl_opt_latent.pt", sysm)
    assert back.meta["input_domain"] == [[-1.0], [2.0]]
    torch.testing.assert_close(back.simulate(y, x0, dt, u=u), xh, rtol=0, atol=0)
    assert xh.shape == (3, 50, 2)
    # ż = φ̂(z, y, ū): RK4 with y linear from y_k to y_{k+1} and u_k held over the step,
    # ū = (u − c)/r the input scaled by U = [−1, 2] (c = 0.5, r = 1.5); a constant input is
    # the frozen latent dynamics
    mats = obs.model.phi.matrices()
    ubar = (u - 0.5) / 1.5
    u0 = torch.full((3, 50, 1), 1.3, dtype=D64)
    for uu, ub in ((u, ubar), (u0, torch.full_like(u0, 0.8 / 1.5))):
        def phi(zz, yk, uk):
            return obs.model.phi.apply(mats, zz, torch.cat([yk, uk], -1))
        with torch.no_grad():
            zr = obs.model.T(x0)
            ref = [zr]
            for k in range(49):
                zr = _rk4_linear_y(phi, zr, y[:, k], y[:, k + 1], ub[:, k], dt)
                ref.append(zr)
            ref = torch.stack(ref, 1)
        z = obs.simulate_latent(y, obs.model.T(x0), dt, u=uu)
        assert z.shape == (3, 50, obs.nz)
        torch.testing.assert_close(z, ref, rtol=0, atol=1e-12)
        if uu is u:
            torch.testing.assert_close(xh, obs.model.tau(ref).detach(), rtol=0, atol=1e-12)
    # causal in y and u: x̂(t_k) from y_0 … y_k and u_0 … u_{k-1} (u_k acts on the step after t_k)
    y2, u2 = y.clone(), u.clone()
    y2[:, 30:] += 1.0
    u2[:, 30:] = 0.5 * (u2[:, 30:] + 0.5)            # still inside U
    xy, xu = obs.simulate(y2, x0, dt, u=u), obs.simulate(y, x0, dt, u=u2)
    assert torch.equal(xy[:, :30], xh[:, :30]) and torch.equal(xu[:, :31], xh[:, :31])
    assert float((xy[:, 30] - xh[:, 30]).abs().min()) > 1e-6
    assert float((xu[:, 31] - xh[:, 31]).abs().min()) > 1e-7
    with pytest.raises(DataError, match="pass u"):
        obs.simulate(y, x0, dt)
    with pytest.raises(DataError, match="u must have shape"):
        obs.simulate(y, x0, dt, u=u[:, :10])
    with pytest.raises(DataError, match="leaves input_domain"):   # U = [−1, 2]
        obs.simulate(y, x0, dt, u=torch.full_like(u, 2.5))
    from kkl_casadi.kkl import KKLObserver
    bare = KKLObserver(obs.model, "bare")   # no system: U from the model's input scaling
    torch.testing.assert_close(bare.simulate(y, x0, dt, u=u), xh, rtol=0, atol=0)
    with pytest.raises(DataError, match=r"leaves input_domain \[-1.0\]..\[2.0\]"):
        bare.simulate(y, x0, dt, u=torch.full_like(u, 2.5))
    psi = obs.psi_kkl(torch.zeros(2, 2, dtype=D64), torch.ones(2, 1, dtype=D64))
    assert psi.shape == (2, 2, 2)


def test_autonomous_observer_refuses_an_input():
    from kkl_casadi import systems
    sysm = systems.van_der_pol()
    model = build_model(2, 1, sysm.domain, dict(PRESETS["smoke"]), "noderen", generator(0))
    from kkl_casadi.kkl import KKLObserver
    obs = KKLObserver(model, "kkl_opt", system=sysm)
    y = torch.zeros(1, 5, 1, dtype=D64)
    with pytest.raises(DataError, match="no inputs"):
        obs.simulate(y, torch.zeros(1, 2, dtype=D64), 0.01, u=torch.zeros(1, 5, 1, dtype=D64))
    with pytest.raises(ConfigError, match="closed-form"):
        bind_input(torch.zeros(3, 3, dtype=D64), 2, _driven_linear().to_torch(),
                   lambda x: x, lambda z, v: z)
