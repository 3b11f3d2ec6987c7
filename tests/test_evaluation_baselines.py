"""Baseline observers (kkl_casadi.evaluation.baselines, .mhe): open loop, EKF, P̂⁻¹-gain
observer, UKF, MHE."""

import math

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg
import torch

from kkl_casadi import SymbolicSystem, systems
from kkl_casadi.errors import ConfigError, DataError, SystemDefinitionError
from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, OpenLoop, PGain
from kkl_casadi.evaluation.mhe import MHE
from kkl_casadi.evaluation.plant import NoiseSpec, simulate_plant
from kkl_casadi.systems import linear, van_der_pol

A_LIN = np.array([[0.0, 1.0], [-2.0, -0.5]])
C_LIN = np.array([[1.0, 0.0]])
Q_LIN = np.diag([1.0, 0.5])
R_LIN = np.array([[0.3]])


@pytest.fixture(scope="module")
def lin():
    return linear(A_LIN, C_LIN, domain=([-5.0, -5.0], [5.0, 5.0]))


@pytest.fixture(scope="module")
def vdp():
    return van_der_pol()


def _rk4_lin(fun, x, y0, y1, dt):
    """RK4 of ``x' = fun(x, y(t))`` with y linear from y0 to y1 over the step."""
    ym = 0.5 * (y0 + y1)
    k1 = fun(x, y0)
    k2 = fun(x + dt / 2 * k1, ym)
    k3 = fun(x + dt / 2 * k2, ym)
    k4 = fun(x + dt * k3, y1)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _rk4(fun, x, dt):
    k1 = fun(x)
    k2 = fun(x + dt / 2 * k1)
    k3 = fun(x + dt / 2 * k2)
    k4 = fun(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _numpy_ekf_ct(f, h, A, C, Q, R, y, x0, dt):
    """Hand-written continuous EKF, joint RK4 on the stacked (x, vec S), y linear between the
    samples (RK4 stages at y_k, the midpoint twice, y_{k+1}): the estimate at every sample."""
    n = x0.size
    Ri = np.linalg.inv(R)

    def rhs(z, yk):
        x, S = z[:n], z[n:].reshape(n, n)
        Ax, Cx = A(x), C(x)
        dx = f(x) + S @ Cx.T @ Ri @ (yk - h(x))
        dS = Ax @ S + S @ Ax.T + Q - S @ Cx.T @ Ri @ Cx @ S
        return np.concatenate([dx, dS.ravel()])

    z = np.concatenate([x0, np.eye(n).ravel()])
    xs, Ss = [x0], [np.eye(n)]
    for k in range(y.shape[0] - 1):
        y0, y1 = y[k], y[k + 1]
        ym = 0.5 * (y0 + y1)
        k1 = rhs(z, y0)
        k2 = rhs(z + dt / 2 * k1, ym)
        k3 = rhs(z + dt / 2 * k2, ym)
        k4 = rhs(z + dt * k3, y1)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(z[:n])
        Ss.append(z[n:].reshape(n, n))
    return np.array(xs), np.array(Ss)


def _casadi_rk4_map(fx, xs, dt):
    """The RK4 step of ``ẋ = fx(xs)`` over dt and its Jacobian, built and differentiated by
    CasADi (an independent reference for the EKF's prediction)."""
    f = ca.Function("f", [xs], [fx])
    k1 = f(xs)
    k2 = f(xs + dt / 2 * k1)
    k3 = f(xs + dt / 2 * k2)
    k4 = f(xs + dt * k3)
    step = xs + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [xs], [step, ca.jacobian(step, xs)])


def _numpy_ekf_sd(F, h, C, Q, R, S0, y, x0, dt):
    """Hand-written sampled-data EKF: at each sample the update with y_k (R_d = R / dt), then
    the prediction with the RK4 map F and its Jacobian (Q_d = Q dt); x̂_{k|k} and S_{k|k}."""
    Qd, Rd = Q * dt, R / dt
    x, S = x0.copy(), S0.copy()
    xs, Ss = [], []
    for k, yk in enumerate(y):
        Ck = C(x)
        G = S @ Ck.T @ np.linalg.inv(Ck @ S @ Ck.T + Rd)
        x = x + G @ (yk - h(x))
        S = S - G @ Ck @ S
        xs.append(x)
        Ss.append(S)
        step, Phi = F(x)
        x, S = np.array(step).ravel(), np.array(Phi) @ S @ np.array(Phi).T + Qd
    return np.array(xs), np.array(Ss)


def test_ekf_ct_riccati_converges_to_are_and_kalman_gain(lin):
    ekf = EKFContinuous(lin, Q_LIN, R_LIN)
    y = torch.zeros(1, 2501, 1, dtype=torch.float64)
    _, S = ekf.simulate_with_cov(y, torch.zeros(1, 2, dtype=torch.float64), 0.01)
    S_are = scipy.linalg.solve_continuous_are(A_LIN.T, C_LIN.T, Q_LIN, R_LIN)
    S_end = S[0, -1].numpy()
    assert np.linalg.norm(S_end - S_are) / np.linalg.norm(S_are) < 1e-10
    assert np.allclose(S_end, S_end.T, atol=0)
    L, P, _ = control.lqe(A_LIN, np.eye(2), C_LIN, Q_LIN, R_LIN)
    assert np.allclose(S_end @ C_LIN.T @ np.linalg.inv(R_LIN), L, rtol=1e-9, atol=1e-12)
    assert np.allclose(P, S_are, rtol=1e-9)


def test_ekf_riccati_converges_to_the_discrete_are(lin):
    """The sampled-data EKF's prediction covariance tends to the discrete ARE of the RK4
    transition matrix with Q_d = Q dt, R_d = R / dt (scipy), its filtered one to the update
    of it, and both to the continuous ARE as dt → 0."""
    dt = 0.01
    y = torch.zeros(1, 3000, 1, dtype=torch.float64)
    _, S = EKF(lin, Q_LIN, R_LIN).simulate_with_cov(y, torch.zeros(1, 2, dtype=torch.float64),
                                                    dt)
    Phi = sum(np.linalg.matrix_power(dt * A_LIN, k) / math.factorial(k) for k in range(5))
    P = scipy.linalg.solve_discrete_are(Phi.T, C_LIN.T, Q_LIN * dt, R_LIN / dt)
    G = P @ C_LIN.T @ np.linalg.inv(C_LIN @ P @ C_LIN.T + R_LIN / dt)
    S_filt = P - G @ C_LIN @ P
    assert np.linalg.norm(S[0, -1].numpy() - S_filt) / np.linalg.norm(S_filt) < 1e-9
    S_are = scipy.linalg.solve_continuous_are(A_LIN.T, C_LIN.T, Q_LIN, R_LIN)
    assert np.linalg.norm(S_filt - S_are) / np.linalg.norm(S_are) < 0.02


def test_ekf_on_linear_plant_equals_hand_written_kalman_filter(lin):
    x0 = torch.tensor([[1.0, -1.0], [0.5, 2.0], [-2.0, 0.0]], dtype=torch.float64)
    xh0 = torch.tensor([[-1.0, 1.0], [0.0, 0.0], [2.0, 2.0]], dtype=torch.float64)
    plant = simulate_plant(lin, x0, NoiseSpec("MW", sigma_v=0.5, sigma_w=0.25), dt=0.01,
                           n_steps=400, seed=5)
    for ekf, ref in ((EKFContinuous(lin, Q_LIN, R_LIN), "ct"), (EKF(lin, Q_LIN, R_LIN), "sd")):
        xh, S = ekf.simulate_with_cov(plant.y, xh0, 0.01)
        assert xh.shape == plant.x.shape
        assert torch.equal(ekf.simulate(plant.y, xh0, 0.01), xh)
        for i in range(3):
            yi, x0i = plant.y[i].numpy(), xh0[i].numpy()
            if ref == "ct":
                ref_x, ref_S = _numpy_ekf_ct(lambda x: A_LIN @ x, lambda x: C_LIN @ x,
                                             lambda x: A_LIN, lambda x: C_LIN, Q_LIN, R_LIN,
                                             yi, x0i, 0.01)
            else:
                ref_x, ref_S, _ = _kalman_filtered(A_LIN, C_LIN, Q_LIN, R_LIN, np.eye(2), yi,
                                                   x0i, 0.01)
            assert np.max(np.abs(xh[i].numpy() - ref_x)) < 1e-10
            assert np.max(np.abs(S[i].numpy() - ref_S)) < 1e-10
        # the filter works: late error far below the initial one
        assert (xh[:, -100:] - plant.x[:, -100:]).norm(dim=-1).mean() < 0.5


def test_ekf_on_vdp_uses_the_casadi_jacobians(vdp):
    x0 = torch.tensor([[1.0, 1.0], [-1.5, 2.0]], dtype=torch.float64)
    xh0 = torch.tensor([[0.0, 0.0], [1.0, -2.0]], dtype=torch.float64)
    plant = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=150, seed=2)
    xs = ca.SX.sym("x", 2)
    fx = ca.vertcat(xs[1], (1 - xs[0] ** 2) * xs[1] - xs[0])
    Af = ca.Function("A", [xs], [ca.jacobian(fx, xs)])
    ff = ca.Function("f", [xs], [fx])
    F = _casadi_rk4_map(fx, xs, 0.01)
    xh, S = EKFContinuous(vdp, 1.0, 1.0).simulate_with_cov(plant.y, xh0, 0.01)
    xd, Sd = EKF(vdp, 1.0, 1.0).simulate_with_cov(plant.y, xh0, 0.01)
    for i in range(2):
        ref_x, ref_S = _numpy_ekf_ct(lambda x: np.array(ff(x)).ravel(), lambda x: x[:1],
                                     lambda x: np.array(Af(x)), lambda x: np.array([[1.0, 0.0]]),
                                     np.eye(2), np.eye(1), plant.y[i].numpy(), xh0[i].numpy(),
                                     0.01)
        assert np.max(np.abs(xh[i].numpy() - ref_x)) < 1e-10
        assert np.max(np.abs(S[i].numpy() - ref_S)) < 1e-10
        ref_x, ref_S = _numpy_ekf_sd(F, lambda x: x[:1], lambda x: np.array([[1.0, 0.0]]),
                                     np.eye(2), np.eye(1), np.eye(2), plant.y[i].numpy(),
                                     xh0[i].numpy(), 0.01)
        assert np.max(np.abs(xd[i].numpy() - ref_x)) < 1e-10
        assert np.max(np.abs(Sd[i].numpy() - ref_S)) < 1e-10


def test_sampled_data_ekf_has_no_bias_without_noise(vdp):
    """Without noise the sampled-data EKF converges to the plant (up to the integrators'
    error), and the continuous-time one with y linear between samples carries no one-sample
    lag: its error shrinks like dt²."""
    x0 = torch.tensor([[1.0, 1.0], [-1.5, 2.0]], dtype=torch.float64)
    errs = {}
    for dt in (0.02, 0.01):
        plant = simulate_plant(vdp, x0, "N", dt=dt, horizon=20.0)
        late = plant.t >= 15.0
        for name, obs in (("ekf", EKF(vdp)), ("ekf_ct", EKFContinuous(vdp))):
            e = (obs.simulate(plant.y, x0 * 0, dt) - plant.x)[:, late].norm(dim=-1).max()
            errs[name, dt] = float(e)
    assert errs["ekf", 0.01] < 1e-5 and errs["ekf", 0.02] < 1e-5, errs
    assert errs["ekf_ct", 0.01] < 1e-4, errs
    # the held-y lag of the 0.1 scheme gave an O(dt) error (about 1e-2 here), halving with dt;
    # y linear between samples leaves an O(dt²) one
    assert errs["ekf_ct", 0.01] < errs["ekf_ct", 0.02] / 3.5, errs


def test_open_loop_equals_noise_free_plant(vdp):
    x0 = torch.tensor([[1.0, 1.0], [-1.5, 2.0]], dtype=torch.float64)
    coarse = simulate_plant(vdp, x0, NoiseSpec("q"), dt=0.01, n_steps=120, substeps=1)
    xh = OpenLoop(vdp).simulate(coarse.y, x0, 0.01)
    assert xh.shape == coarse.x.shape
    assert torch.equal(xh, coarse.x)
    # the protocol's plant is integrated more finely: close to the observer's RK4, not equal
    fine = simulate_plant(vdp, x0, NoiseSpec("q"), dt=0.01, n_steps=120)
    d = float((fine.x - xh).abs().max())
    assert 0 < d < 1e-7, d


def test_pgain_with_are_inverse_is_the_steady_state_kalman_filter(lin):
    S_are = scipy.linalg.solve_continuous_are(A_LIN.T, C_LIN.T, Q_LIN, R_LIN)
    S_t = torch.tensor(S_are)
    pg = PGain(lin, lambda x: S_t.to(x.dtype).expand(*x.shape[:-1], 2, 2), R_LIN)
    x0 = torch.tensor([[1.0, -1.0], [0.5, 2.0]], dtype=torch.float64)
    xh0 = torch.tensor([[-1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    plant = simulate_plant(lin, x0, "M", dt=0.01, n_steps=300, seed=9)
    xh = pg.simulate(plant.y, xh0, 0.01)
    K = S_are @ C_LIN.T @ np.linalg.inv(R_LIN)
    for i in range(2):
        yk = plant.y[i].numpy()
        x = xh0[i].numpy()
        ref = [x]
        for k in range(300):
            x = _rk4_lin(lambda z, y: A_LIN @ z + K @ (y - C_LIN @ z), x, yk[k], yk[k + 1],
                         0.01)
            ref.append(x)
        assert np.max(np.abs(xh[i].numpy() - np.array(ref))) < 1e-12


def test_pgain_state_dependent_gain_on_vdp(vdp):
    def info_inv(x):  # SPD, state dependent
        d = 1.0 + x[..., 0] ** 2
        z = torch.zeros_like(d)
        return torch.stack([torch.stack([d, 0.3 + z], -1), torch.stack([0.3 + z, 2.0 + z], -1)],
                           -2)

    x0 = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    xh0 = torch.tensor([[-1.0, 0.5]], dtype=torch.float64)
    plant = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=100, seed=4)
    xh = PGain(vdp, info_inv, 0.5).simulate(plant.y, xh0, 0.01)[0].numpy()
    yk = plant.y[0].numpy()

    def rhs(x, y):
        Pi = np.array([[1 + x[0] ** 2, 0.3], [0.3, 2.0]])
        f = np.array([x[1], (1 - x[0] ** 2) * x[1] - x[0]])
        return f + Pi @ np.array([1.0, 0.0]) * (y[0] - x[0]) / 0.5

    x = xh0[0].numpy()
    for k in range(100):
        x = _rk4_lin(rhs, x, yk[k], yk[k + 1], 0.01)
        assert np.max(np.abs(xh[k + 1] - x)) < 1e-12


def test_observers_are_causal_without_lag(vdp):
    """x̂(t_j) depends on y_0 ... y_j only, and on y_j already (no one-sample lag)."""
    x0 = torch.tensor([[1.0, 1.0]], dtype=torch.float64)
    plant = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=60, seed=1)
    y2 = plant.y.clone()
    y2[:, 30:] += 5.0
    xh0 = torch.zeros(1, 2, dtype=torch.float64)
    for obs in (EKF(vdp), EKFContinuous(vdp), UKF(vdp), OpenLoop(vdp),
                PGain(vdp, lambda x: torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2))):
        a, b = obs.simulate(plant.y, xh0, 0.01), obs.simulate(y2, xh0, 0.01)
        assert a.shape == (1, 61, 2)
        assert torch.equal(a[:, :30], b[:, :30]), obs.name
        if obs.name != "open_loop":
            assert not torch.equal(a[:, 30], b[:, 30]), obs.name


def test_bad_input_gives_typed_errors(vdp):
    ekf = EKF(vdp)
    xh0 = torch.zeros(2, 2, dtype=torch.float64)
    y = torch.zeros(2, 10, 1, dtype=torch.float64)
    with pytest.raises(DataError):
        ekf.simulate(torch.zeros(2, 10, 2, dtype=torch.float64), xh0, 0.01)   # ny mismatch
    with pytest.raises(DataError):
        ekf.simulate(torch.zeros(3, 10, 1, dtype=torch.float64), xh0, 0.01)   # batch mismatch
    with pytest.raises(DataError):
        ekf.simulate(y, torch.zeros(2, 3, dtype=torch.float64), 0.01)          # nx mismatch
    with pytest.raises(DataError):
        ekf.simulate(torch.zeros(2, 10, dtype=torch.float64), xh0, 0.01)       # 2-D y
    bad = y.clone()
    bad[1, 4, 0] = float("nan")
    for obs in (ekf, OpenLoop(vdp), PGain(vdp, lambda x: torch.eye(2, dtype=x.dtype))):
        with pytest.raises(DataError, match="NaN"):
            obs.simulate(bad, xh0, 0.01)
    with pytest.raises(DataError):
        ekf.simulate(y, xh0, 0.0)
    with pytest.raises(DataError):
        ekf.simulate(y.float(), xh0, 0.01)                                      # dtype mismatch
    with pytest.raises(ConfigError):
        EKF(vdp, R=np.array([[0.0]]))                                          # R not PD
    with pytest.raises(ConfigError):
        EKF(vdp, Q=np.ones((3, 3)))                                            # wrong shape
    with pytest.raises(ConfigError):
        EKF(vdp, Q=np.array([[1.0, 2.0], [0.0, 1.0]]))                         # not symmetric
    with pytest.raises(ConfigError):
        EKF(vdp, Q=-1.0)
    with pytest.raises(ConfigError):
        PGain(vdp, "not callable")
    with pytest.raises(ConfigError):
        PGain(vdp, lambda x: torch.zeros(*x.shape[:-1], 3, 3, dtype=x.dtype)).simulate(
            y, xh0, 0.01)


# ---------------------------------------------------------------- UKF and MHE
def _kalman_filtered(A, C, Q, R, S0, y, x0, dt):
    """Discrete Kalman filter (matrix formulas, numpy) of the RK4 transition matrix
    Φ = Σ_{k≤4} (dt A)^k / k!, with Q_d = Q dt, R_d = R / dt: update with y_k, then predict.
    Returns the filtered x̂_{k|k}, P_{k|k} and the predictions x̂_{k|k-1}."""
    Phi = sum(np.linalg.matrix_power(dt * A, k) / math.factorial(k) for k in range(5))
    Qd, Rd = Q * dt, R / dt
    xs, Ps, pred = [], [], []
    x, P = x0.copy(), S0.copy()
    for yk in y:
        pred.append(x)
        Sy = C @ P @ C.T + Rd
        G = P @ C.T @ np.linalg.inv(Sy)
        x, P = x + G @ (yk - C @ x), P - G @ Sy @ G.T
        xs.append(x)
        Ps.append(P)
        x, P = Phi @ x, Phi @ P @ Phi.T + Qd
    return np.array(xs), np.array(Ps), np.array(pred)


def _linear_case():
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    C = np.array([[1.0, 0.5]])
    Q, R, S0 = np.diag([0.3, 0.7]), np.array([[0.2]]), np.diag([1.0, 2.0])
    g = torch.Generator().manual_seed(0)
    y = torch.randn(3, 40, 1, generator=g, dtype=torch.float64)
    x0 = torch.randn(3, 2, generator=g, dtype=torch.float64)
    return systems.linear(A, C), A, C, Q, R, S0, y, x0, 0.05


def test_ukf_is_the_kalman_filter_of_a_linear_plant():
    sysm, A, C, Q, R, S0, y, x0, dt = _linear_case()
    xs, Ss = UKF(sysm, Q, R, S0=S0).simulate_with_cov(y, x0, dt)
    for b in range(y.shape[0]):
        xr, Pr, _ = _kalman_filtered(A, C, Q, R, S0, y[b].numpy(), x0[b].numpy(), dt)
        np.testing.assert_allclose(xs[b].numpy(), xr, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ss[b].numpy(), Pr, rtol=0, atol=1e-12)


@pytest.mark.parametrize("horizon", [1, 4])
def test_mhe_is_the_kalman_filter_of_a_linear_plant(horizon):
    # with the filtering arrival cost the MHE of a linear-Gaussian plant is the Kalman filter
    # for every window length
    sysm, A, C, Q, R, S0, y, x0, dt = _linear_case()
    mhe = MHE(sysm, Q, R, S0=S0, horizon=horizon, ipopt={"tol": 1e-12})
    xs = mhe.simulate(y[:2, :25], x0[:2], dt)
    assert mhe.failures == 0 and mhe.seconds_per_step > 0
    for b in range(2):
        xr, _, _ = _kalman_filtered(A, C, Q, R, S0, y[b, :25].numpy(), x0[b].numpy(), dt)
        np.testing.assert_allclose(xs[b].numpy(), xr, rtol=0, atol=1e-9)


def test_ukf_update_is_exact_for_a_quadratic_output():
    # ẋ = 0, y = x₁² + x₂, x ~ N(m, diag(s₁, s₂)): with κ = 3 − n, β = 0 the unscented
    # transform has the Gaussian's moments up to order 4, so ŷ, P_xy, P_yy are exact:
    # ŷ = m₁² + s₁ + m₂, P_xy = (2 m₁ s₁, s₂), P_yy = 2 s₁² + 4 m₁² s₁ + s₂ + R/dt
    x = ca.SX.sym("x", 2)
    sysm = SymbolicSystem(x, 0 * x, x[0] ** 2 + x[1], domain=([-3, -3], [3, 3]))
    m, s1, s2, dt, R, yv = np.array([0.7, -0.4]), 0.3, 0.5, 0.1, 0.2, 1.3
    ukf = UKF(sysm, Q=0.4, R=R, S0=np.diag([s1, s2]), alpha=1.0, beta=0.0, kappa=1.0)
    xs, Ss = ukf.simulate_with_cov(torch.full((1, 1, 1), yv, dtype=torch.float64),
                                   torch.as_tensor(m)[None], dt)
    yhat = m[0] ** 2 + s1 + m[1]
    Pxy = np.array([2 * m[0] * s1, s2])
    Pyy = 2 * s1 ** 2 + 4 * m[0] ** 2 * s1 + s2 + R / dt
    np.testing.assert_allclose(xs[0, 0].numpy(), m + Pxy / Pyy * (yv - yhat), rtol=0,
                               atol=1e-13)
    np.testing.assert_allclose(Ss[0, 0].numpy(),
                               np.diag([s1, s2]) - np.outer(Pxy, Pxy) / Pyy, rtol=0, atol=1e-13)


def test_mhe_tracks_van_der_pol_without_noise():
    sysm = systems.van_der_pol()
    x0 = torch.tensor([[1.5, -1.0]], dtype=torch.float64)
    run = simulate_plant(sysm, x0, "N", dt=0.02, horizon=12.0, seed=0)
    xs = MHE(sysm, 1.0, 1.0, horizon=5).simulate(run.y, torch.tensor([[-1.0, 1.5]],
                                                                      dtype=torch.float64), 0.02)
    assert float((xs[0, 0] - run.x[0, 0]).norm()) > 2.0
    assert float((xs[0, -50:] - run.x[0, -50:]).norm(dim=-1).max()) < 1e-3


def test_mhe_refuses_bad_options():
    sysm = systems.van_der_pol()
    with pytest.raises(ConfigError, match="horizon must be a positive integer"):
        MHE(sysm, horizon=0)
    with pytest.raises(ConfigError):
        MHE(sysm, Q=np.diag([1.0, 0.0]))
    with pytest.raises(SystemDefinitionError, match="SymbolicSystem"):
        MHE(object())
    with pytest.raises(ConfigError, match="n \\+ λ > 0"):
        UKF(sysm, kappa=-2.0)
