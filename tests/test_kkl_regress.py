"""kkl_casadi.kkl.regress: the KKL observer with fixed filters, maps fitted by regression.

References: scipy's first-order-hold discretisation and the matrix exponential (the filter's
exact step, y linear between samples), the closed form of a ramp's response, the discrete and
continuous Sylvester equations (the linear immersion), the closed form of the latent error.
"""

import json

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import torch

from kkl_casadi import systems
from kkl_casadi.errors import CheckpointError, ConfigError, DataError
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.plant import PLANT_SUBSTEPS, simulate_plant
from kkl_casadi.kkl.regress import (RegressionKKL, default_eigenvalues, filter_bank,
                                    filter_outputs, fit_regression_kkl,
                                    load_regression_kkl)


def _oscillator():
    """x₁' = x₂, x₂' = −x₁, y = x₁, started anywhere in [−1, 1]² (|x| is conserved)."""
    x = ca.SX.sym("x", 2)
    return systems.SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0],
                                  domain=([-3.0, -3.0], [3.0, 3.0]), name="osc",
                                  init_box=([-1.0, -1.0], [1.0, 1.0]))


def test_filter_bank_layout_two_outputs():
    f, g = filter_bank([0.5, 2.0], ny=2)
    np.testing.assert_array_equal(f, [-0.5, -2.0, -0.5, -2.0])
    np.testing.assert_array_equal(g, [[0.5, 0.0], [2.0, 0.0], [0.0, 0.5], [0.0, 2.0]])
    np.testing.assert_allclose(default_eigenvalues(3, 0.2, 2.0),
                               0.2 * 10.0 ** (np.arange(7) / 6), rtol=1e-14)


def _foh_coefficients(f, g, dt):
    """``(Φ, Γ₀, Γ₁)`` of the exact step ``z_{k+1} = Φ z_k + Γ₀ y_k + Γ₁ (y_{k+1} − y_k)`` of
    ``ż = diag(f) z + G y`` with y linear over the step, from the matrix exponential of the
    augmented system ``(z, y, s)``, ``ẏ = s/dt``, ``ṡ = 0`` (independent of the closed form in
    the library)."""
    n, m = g.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n], big[:n, n:n + m] = np.diag(f) * dt, g * dt
    big[n:n + m, n + m:] = np.eye(m)
    E = scipy.linalg.expm(big)
    return E[:n, :n], E[:n, n:n + m], E[:n, n + m:]


def test_filter_outputs_is_the_exact_first_order_hold_step():
    """Against scipy.signal.cont2discrete(method="foh") run by scipy.signal.dlsim (its state
    is ξ_k = z_k − D_d y_k), and against the closed form of a ramp: y linear between samples,
    the step is exact; one sample in, one latent state out, z[:, 0] = z_0."""
    rng = np.random.default_rng(0)
    f, g = filter_bank([0.3, 1.1, 4.0], ny=2)
    dt, N = 0.05, 40
    y = rng.standard_normal((3, N, 2))
    z0 = rng.standard_normal((3, f.size))
    z = filter_outputs(torch.from_numpy(y), torch.from_numpy(f), torch.from_numpy(g), dt,
                       torch.from_numpy(z0)).numpy()
    assert z.shape == (3, N, f.size)
    n = f.size
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((np.diag(f), g, np.eye(n),
                                                    np.zeros((n, 2))), dt, method="foh")
    for b in range(3):
        _, ref, _ = scipy.signal.dlsim((Ad, Bd, Cd, Dd, dt), y[b], x0=z0[b] - Dd @ y[b, 0])
        np.testing.assert_allclose(z[b], ref, rtol=0, atol=1e-13)
    # the augmented exponential agrees (the step as the library states it)
    Phi, G0, G1 = _foh_coefficients(f, g, dt)
    np.testing.assert_allclose(z[:, 1], z0 @ Phi.T + y[:, 0] @ G0.T
                               + (y[:, 1] - y[:, 0]) @ G1.T, rtol=0, atol=1e-14)
    # a ramp y = α + β t: z = y − β/λ + (z_0 − α + β/λ) e^{−λt} at every sample, which
    # the zero-order hold misses by about β dt / 2
    lam = -f
    t = dt * np.arange(N)[:, None]
    alpha, beta = 0.4, -1.3
    yr = np.broadcast_to(alpha + beta * t, (N, 2))[None].copy()
    zr0 = rng.standard_normal((1, n))
    zr = filter_outputs(torch.from_numpy(yr), torch.from_numpy(f), torch.from_numpy(g), dt,
                        torch.from_numpy(zr0)).numpy()[0]
    ref = alpha + beta * t - beta / lam + (zr0 - alpha + beta / lam) * np.exp(-lam * t)
    np.testing.assert_allclose(zr, ref, rtol=0, atol=1e-13)
    # a single sample: the initial state alone
    one = filter_outputs(torch.from_numpy(y[:, :1]), torch.from_numpy(f), torch.from_numpy(g),
                         dt, torch.from_numpy(z0))
    assert one.shape == (3, 1, n) and torch.equal(one[:, 0], torch.from_numpy(z0))


def test_filter_coefficients_keep_their_digits_in_float32():
    """λ dt = 2·10⁻⁴: one step from z_0 = 0 with y = (0, 1) is g·b₁, the weight of the
    slope, within a few float32 roundings of b₁ = (x − (1 − e^{−x}))/(λx), x = λ dt (the
    direct float32 formula 1/λ − (1 − a)/(λ² dt) is off by up to a relative 2ε/x² ≈ 3, ε the
    rounding of a); with y = (1, 1) it is
    g·b₀, b₀ = (1 − e^{−x})/λ, checked in float64 (in float32 b₀ follows the rounded a, which
    keeps the DC gain of the step)."""
    lam, dt = 0.2, 1e-3
    f, g = filter_bank([lam], ny=1)
    x = lam * dt
    b1 = (x + np.expm1(-x)) / (lam * x)       # float64 cancellation: relative 2 eps/x ≈ 1e-12
    b0 = -np.expm1(-x) / lam
    for y, ref, dtypes in (([0.0, 1.0], lam * b1, (torch.float64, torch.float32)),
                           ([1.0, 1.0], lam * b0, (torch.float64,))):
        for dtype in dtypes:
            rtol = 1e-11 if dtype == torch.float64 else 4e-7
            z = filter_outputs(torch.tensor([[[y[0]], [y[1]]]], dtype=dtype),
                               torch.from_numpy(f).to(dtype), torch.from_numpy(g).to(dtype),
                               dt, torch.zeros(1, 1, dtype=dtype))
            assert z.dtype == dtype
            np.testing.assert_allclose(float(z[0, 1, 0]), ref, rtol=rtol, atol=0)
    # y ≡ 1 from z_0 = 1 stays at 1 in float32: the step's DC gain is 1 in its own dtype
    ones = torch.ones(1, 200, 1, dtype=torch.float32)
    z = filter_outputs(ones, torch.from_numpy(f).float(), torch.from_numpy(g).float(), dt,
                       torch.ones(1, 1))
    assert torch.equal(z, torch.ones_like(z))


def test_filtered_output_of_a_linear_plant_is_T_x():
    """The oscillator's output through the filters, y linear between the samples.

    Sampled: with the exact sample-to-sample flow Φ = e^{A dt}, z_k − T_d x_k = e^{F t_k}
    (z_0 − T_d x_0) exactly, T_d the solution of the discrete Sylvester equation
    T_d Φ = e^{F dt} T_d + (Γ₀ − Γ₁) C + Γ₁ C Φ of the step.  The plant integrates RK4 in
    PLANT_SUBSTEPS = s substeps h = dt/s, a flow within s·h⁵/100 of e^{A dt} (‖A‖ = 1): each
    sample kicks z − T_d x by at most (1 + ‖T_d‖) s h⁵/100 |x|, forgotten at the rate λ_min,
    far below the rounding tolerance 1e-12 (asserted).

    Continuous: T_c A = F T_c + G C (T_c x is the filtered smooth output), and
    ė = F e + G (y_lin − y) for e = z − T_c x: with unit DC gain and a positive impulse
    response, |e| ≤ e^{−λt}|e_0| + max |y_lin − y| ≤ e^{−λt}|e_0| + dt²/8 · max |ÿ|, ÿ = −x₁,
    |x| constant; the mean of y_lin − y over a step is dt²/12 · ÿ, so the error is about
    dt²/12 · |T_c x| (not less than half of that here).  The zero-order hold would leave a lag
    of about dt/2 · |ẏ|, 400 times more.
    """
    sysm = _oscillator()
    dt = 0.01
    A = np.array([[0.0, 1.0], [-1.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    f, g = filter_bank([1.0, 1.7, 2.5, 3.1, 4.4], ny=1)
    n = f.size
    Phi_z, G0, G1 = _foh_coefficients(f, g, dt)
    Phi = scipy.linalg.expm(A * dt)
    # vec(T Φ − diag(a) T) = (Φᵀ ⊗ I − I ⊗ diag(a)) vec(T) = vec((Γ₀ − Γ₁) C + Γ₁ C Φ)
    lhs = np.kron(Phi.T, np.eye(n)) - np.kron(np.eye(2), Phi_z)
    rhs = (G0 - G1) @ C + G1 @ C @ Phi
    T_d = np.linalg.solve(lhs, rhs.reshape(-1, order="F")).reshape(n, 2, order="F")
    T_c = scipy.linalg.solve_sylvester(-np.diag(f), A, g @ C)   # −F T + T A = G C
    x0 = torch.tensor([[0.7, -0.2], [-0.4, 0.9]], dtype=torch.float64)
    tr = simulate_plant(sysm, x0, "N", dt=dt, horizon=60.0)
    K = tr.n_steps
    assert tr.y.shape == (2, K + 1, 1) and tr.x.shape == (2, K + 1, 2)
    z = filter_outputs(tr.y, torch.from_numpy(f), torch.from_numpy(g), dt,
                       torch.zeros(2, n, dtype=torch.float64)).numpy()
    x = tr.x.numpy()
    r = float(np.linalg.norm(x0.numpy(), axis=1).max())
    k0 = 4000                         # e^{−λ t} < e^{−40}: the zero start is forgotten
    s = PLANT_SUBSTEPS
    kick = (1 + np.abs(T_d).sum(1).max()) * s * (dt / s) ** 5 / 100 * r
    assert kick / (1 - np.exp(f.max() * dt)) < 1e-13   # the plant's substeps make Φ exact
    np.testing.assert_allclose(z[:, k0:], x[:, k0:] @ T_d.T, rtol=0, atol=1e-12)
    err_c = np.abs(z[:, k0:] - x[:, k0:] @ T_c.T).max()
    assert err_c <= dt ** 2 / 8 * r + 1e-12
    assert err_c > dt ** 2 / 24 * r    # the interpolation's own error, not zero: T_c ≠ T_d
    assert np.abs(z[:, 10] - x[:, 10] @ T_d.T).max() > 1e-3   # the zero start is not T x_0


@pytest.fixture(scope="module")
def fitted():
    return fit_regression_kkl(_oscillator(), eigenvalues=[1.0, 1.6, 2.5], n_traj=40,
                              horizon=20.0, burn=10.0, hidden=16, layers=2, iters=1500,
                              batch=512, lr=5e-3, seed=3, progress=False)


def test_fit_estimates_the_oscillator(fitted):
    """The fitted observer on fresh trajectories (not the training ones) without noise: its
    held-out fit and its RMSE on [10, 20] s below 0.05, for states of amplitude up to 1.4
    (an open loop keeps its initial error, of that order)."""
    assert isinstance(fitted, RegressionKKL) and fitted.nz == 3
    assert fitted.fit["tau_rms"] < 0.05 and fitted.fit["heldout_traj"] == 4
    ev = evaluate_observers(_oscillator(), {"k": fitted}, test=("N",), n_traj=20, seed=7,
                            horizon=20.0, t_window=(10.0, 20.0), progress=False).block
    assert ev["N"]["k"]["rmse"] < 0.05
    assert ev["N"]["k"]["diverged"] == 0


def test_latent_error_is_exactly_e_Ft(fitted):
    """Two initial latent states under the same measurements: their difference is
    e^{F t}(z_a − z_b), whatever y (contraction by construction)."""
    rng = np.random.default_rng(1)
    y = torch.from_numpy(rng.standard_normal((1, 300, 1)))
    za, zb = torch.from_numpy(rng.standard_normal((2, 1, 3)))
    dt = 0.02
    d = (fitted.latent(y, za, dt) - fitted.latent(y, zb, dt))[0].numpy()
    t = dt * np.arange(300)[:, None]     # one latent state per sample, z(t_0) = z_0
    lam = np.asarray(fitted.eigenvalues)
    np.testing.assert_allclose(d, np.exp(-lam * t) * (za - zb).numpy(), rtol=1e-11,
                               atol=1e-15)


def test_same_seed_same_observer_and_no_global_rng():
    kw = dict(eigenvalues=[1.0, 2.0, 3.0], n_traj=6, horizon=4.0, burn=2.0, hidden=8,
              layers=1, iters=30, batch=64, progress=False)
    state = torch.get_rng_state()
    a = fit_regression_kkl(_oscillator(), seed=5, **kw)
    assert torch.equal(state, torch.get_rng_state())
    b = fit_regression_kkl(_oscillator(), seed=5, **kw)
    c = fit_regression_kkl(_oscillator(), seed=6, **kw)
    pa, pb, pc = (torch.cat([p.flatten() for p in o.tau.parameters()]) for o in (a, b, c))
    assert torch.equal(pa, pb) and not torch.equal(pa, pc)


def test_default_burn_leaves_a_quarter_percent_of_the_zero_start():
    obs = fit_regression_kkl(_oscillator(), eigenvalues=[2.0, 3.0, 4.0], n_traj=4,
                             horizon=4.0, hidden=4, layers=1, iters=1, batch=8,
                             progress=False)
    assert obs.fit["burn"] == 3.0 and np.exp(-2.0 * obs.fit["burn"]) < 2.5e-3
    # t = 3.00 ... 4.00 of the 4 runs (a tenth of 4 rounds to none held out)
    assert obs.fit["n_samples"] == 4 * 101 and obs.fit["heldout_traj"] == 0
    with pytest.raises(ConfigError, match="6/λ_min"):
        fit_regression_kkl(_oscillator(), eigenvalues=[0.5, 1.0], horizon=10.0,
                           progress=False)


def test_simulate_follows_the_input_dtype_and_keeps_the_fit(fitted):
    y = torch.zeros(2, 5, 1, dtype=torch.float32)
    out = fitted.simulate(y, torch.zeros(2, 2, dtype=torch.float32), 0.01)
    assert out.dtype == torch.float32 and out.shape == (2, 5, 2)   # one per sample
    assert next(fitted.tau.parameters()).dtype == torch.float64
    with pytest.raises(DataError, match="no input"):
        fitted.simulate(y, torch.zeros(2, 2, dtype=torch.float32), 0.01,
                        u=torch.zeros(2, 5, 1))
    with pytest.raises(DataError, match="shape"):
        fitted.simulate(torch.zeros(2, 5, 3), torch.zeros(2, 2), 0.01)


def test_save_and_load_give_the_same_estimates(fitted, tmp_path):
    path = fitted.save(tmp_path / "obs.pt")
    back = load_regression_kkl(path, system=_oscillator())
    rng = np.random.default_rng(2)
    y = torch.from_numpy(rng.standard_normal((3, 50, 1)))
    x0 = torch.from_numpy(rng.standard_normal((3, 2)))
    assert torch.equal(back.simulate(y, x0, 0.01), fitted.simulate(y, x0, 0.01))
    assert back.fit == fitted.fit and back.name == "kkl_regress"
    x = ca.SX.sym("x", 2)
    other = systems.SymbolicSystem(x, ca.vertcat(x[1], -2 * x[0]), x[0],
                                   domain=([-3.0, -3.0], [3.0, 3.0]), name="osc")
    with pytest.raises(CheckpointError, match="fingerprint"):
        load_regression_kkl(path, system=other)
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_regression_kkl(tmp_path / "bad.pt")


@pytest.mark.parametrize("kw, match", [
    ({"eigenvalues": [1.0, -2.0]}, "positive"),
    ({"eigenvalues": [1.0, 1.0]}, "distinct"),
    ({"burn": 5.0, "horizon": 5.0}, "burn"),
    ({"iters": 0}, "iters"),
    ({"heldout": 1.0}, "heldout"),
    ({"seed": -1}, "seed"),
])
def test_bad_options_are_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        fit_regression_kkl(_oscillator(), progress=False, **kw)


def test_systems_with_inputs_are_refused():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    sysm = systems.SymbolicSystem(x, -x + u, x, u=u, domain=([-2.0], [2.0]),
                                  input_domain=([-1.0], [1.0]))
    with pytest.raises(ConfigError, match="inputs"):
        fit_regression_kkl(sysm, progress=False)


def test_trajectories_leaving_the_domain_are_refused():
    x = ca.SX.sym("x", 1)
    sysm = systems.SymbolicSystem(x, x, x, domain=([-2.0], [2.0]),
                                  init_box=([1.0], [1.5]))   # ẋ = x leaves at once
    with pytest.raises(DataError, match="stay in the domain"):
        fit_regression_kkl(sysm, horizon=5.0, burn=1.0, iters=1, progress=False)


# --------------------------------------------------------------------------------------------
# kkl_regress in a run: the rates chosen by the run (train_regression_kkl)

def test_output_rate_of_sines_is_their_angular_frequency():
    """ω of y_j = a sin(w_j t + φ) is w_j (RMS of the derivative over RMS of the signal) for
    every amplitude and phase; two outputs give the geometric mean of their rates."""
    from kkl_casadi.kkl.regress import output_rate
    dt = 1e-3
    t = torch.arange(0, 200.0, dt, dtype=torch.float64)
    rng = np.random.default_rng(0)
    amp, ph = rng.uniform(0.5, 3.0, (5, 1)), rng.uniform(0, 6.3, (5, 1))
    w1, w2 = np.pi, 0.2 * np.pi                # whole periods in the 200 s
    y1 = torch.from_numpy(amp) * torch.sin(w1 * t + torch.from_numpy(ph)) + 7.0
    y2 = torch.from_numpy(amp[::-1].copy()) * torch.cos(w2 * t + torch.from_numpy(ph))
    # the difference quotient of a sine: 2 sin(w dt/2)/dt = w (1 − (w dt)²/24 + …)
    assert output_rate(y1.unsqueeze(-1), dt) == pytest.approx(w1, rel=1e-5)
    y = torch.stack([y1, y2], -1)
    assert output_rate(y, dt) == pytest.approx(np.sqrt(w1 * w2), rel=1e-5)
    with pytest.raises(DataError, match="does not move"):
        output_rate(torch.ones(3, 100, 1, dtype=torch.float64), dt)


def test_candidate_banks_span_the_ratio_from_each_scale():
    from kkl_casadi.kkl.regress import candidate_banks
    banks = candidate_banks(3, 2.0, [0.2, 0.5], 10.0)
    assert [b.size for b in banks] == [7, 7]
    for s, b in zip((0.2, 0.5), banks):
        assert b[0] == pytest.approx(0.4 * s / 0.2) and b[-1] == pytest.approx(10 * b[0])
        np.testing.assert_allclose(b[1:] / b[:-1], (10.0) ** (1 / 6), rtol=1e-12)


def test_regression_observer_in_casadi_steps_as_the_torch_filters(fitted):
    """to_casadi(kkl_regress): T, tau and the step of the filters (y linear between the
    samples, steps from 1e-5 s, in the series branch of b₁, to 0.7 s) against the torch
    observer's own rollout."""
    from kkl_casadi.torch_to_casadi import to_casadi
    f = to_casadi(fitted)
    assert set(f) == {"phi", "tau", "T", "step"}
    rng = np.random.default_rng(2)
    steps = np.concatenate([[1e-5, 0.7, 0.05], rng.uniform(0.005, 0.02, 36)])
    y = torch.from_numpy(rng.standard_normal((1, steps.size + 1, 1)))
    xh0 = torch.tensor([[0.3, -0.5]], dtype=torch.float64)
    ref = fitted.simulate(y, xh0, steps)[0].numpy()
    z = f["T"](xh0[0].numpy())
    got = [np.asarray(f["tau"](z)).ravel()]
    for k, h in enumerate(steps):
        z = f["step"](z, y[0, k].numpy(), y[0, k + 1].numpy(), h)
        got.append(np.asarray(f["tau"](z)).ravel())
    np.testing.assert_allclose(np.array(got), ref, rtol=0, atol=1e-12)
    zz, yy = rng.standard_normal(3), rng.standard_normal(1)
    lam = np.asarray(fitted.eigenvalues)
    np.testing.assert_allclose(np.asarray(f["phi"](zz, yy)).ravel(), -lam * zz + lam * yy,
                               rtol=1e-14)
    # the loader's contract: model.T, model.tau, model.phi and simulate_latent
    mphi = fitted.model.phi(torch.from_numpy(zz[None]), torch.from_numpy(yy[None]))
    np.testing.assert_allclose(mphi[0].numpy(), -lam * zz + lam * yy, rtol=1e-14)
    assert fitted.model.T is fitted.T and fitted.model.tau is fitted.tau
    z0 = fitted.T(xh0)
    np.testing.assert_array_equal(fitted.simulate_latent(y, z0, steps).numpy(),
                                  fitted.latent(y, z0, steps).numpy())


_SMOKE = {"iters": 30, "screen_iters": 30, "rate_scales": [0.5, 1.5], "n_traj": 10,
          "span": 8.0, "val_traj": 6}
_EVAL = {"horizon": 12.0, "t_window": (6.0, 12.0)}


def test_the_run_keeps_the_bank_of_lowest_validation_rmse_and_resumes(tmp_path, monkeypatch):
    """With screen_iters = iters the kept observer is the screened one: its Test-M RMSE on
    the validation trajectories of the choice (their own seed), computed here, is the one
    recorded for its bank and the lowest; the files are written, the screening's removed;
    the same call again loads the observer (nothing fitted); other options are refused."""
    from kkl_casadi.evaluation.plant import validation_seed
    from kkl_casadi.kkl import regress
    osc = _oscillator()
    obs, m = regress.train_regression_kkl(osc, preset="smoke", seed=4, out=tmp_path,
                                          options=_SMOKE, evaluation=_EVAL, progress=False)
    cands = m["candidates"]
    assert len(cands) == 2 and m["omega"] == pytest.approx(1.0, rel=0.02)   # ẋ₁ = x₂, ẋ₂ = −x₁
    assert [c["lam_min"] for c in cands] == pytest.approx([0.5 * m["omega"], 1.5 * m["omega"]])
    np.testing.assert_array_equal(obs.eigenvalues, cands[m["chosen"]]["eigenvalues"])
    ev = evaluate_observers(osc, {"k": obs}, test="M", seed=validation_seed(4, "kkl_regress rates"),
                            n_traj=6, n_boot=1, progress=False, **_EVAL).block["M"]["k"]
    assert ev["rmse"] == pytest.approx(cands[m["chosen"]]["val_rmse"], rel=1e-12)
    assert ev["rmse"] == min(c["val_rmse"] for c in cands)
    assert (tmp_path / "observer_kkl_regress.pt").is_file()
    assert (tmp_path / "stage2_kkl_regress.json").is_file()
    assert not (tmp_path / regress.SCREEN_DIR).exists()

    def no_fit(*a, **k):
        raise AssertionError("fitted again")
    monkeypatch.setattr(regress._Fit, "run", no_fit)
    again, m2 = regress.train_regression_kkl(osc, preset="smoke", seed=4, out=tmp_path,
                                             options=_SMOKE, evaluation=_EVAL, progress=False)
    assert m2["candidates"] == json.loads(json.dumps(cands))
    for a, b in ((again.T, obs.T), (again.tau, obs.tau)):
        sa, sb = a.state_dict(), b.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    with pytest.raises(ConfigError, match="another config"):
        regress.train_regression_kkl(osc, preset="smoke", seed=4, out=tmp_path,
                                     options=dict(_SMOKE, iters=31, screen_iters=31),
                                     evaluation=_EVAL, progress=False)


def test_an_interrupted_choice_resumes_after_the_screening(tmp_path, monkeypatch):
    """Stopped at the choice (after every bank's screening), the call resumes from the
    screened banks (no bank screened again) and gives the observer of an uninterrupted call
    bit for bit."""
    from kkl_casadi.kkl import regress
    opts = dict(_SMOKE, screen_iters=10)
    osc = _oscillator()
    ref, _ = regress.train_regression_kkl(osc, preset="smoke", seed=1, out=tmp_path / "a",
                                          options=opts, evaluation=_EVAL, progress=False)
    import kkl_casadi.evaluation.metrics as metrics_mod
    real = metrics_mod.evaluate_observers

    def stop(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(metrics_mod, "evaluate_observers", stop)
    with pytest.raises(KeyboardInterrupt):
        regress.train_regression_kkl(osc, preset="smoke", seed=1, out=tmp_path / "b",
                                     options=opts, evaluation=_EVAL, progress=False)
    assert sorted(p.name for p in (tmp_path / "b" / regress.SCREEN_DIR).iterdir()) == \
        ["bank0.pt", "bank1.pt"]
    monkeypatch.setattr(metrics_mod, "evaluate_observers", real)
    calls = []
    run = regress._Fit.run
    monkeypatch.setattr(regress._Fit, "run", lambda self, n, **k: (calls.append(n),
                                                                    run(self, n, **k)))
    obs, _ = regress.train_regression_kkl(osc, preset="smoke", seed=1, out=tmp_path / "b",
                                          options=opts, evaluation=_EVAL, progress=False)
    assert calls == [opts["iters"] - opts["screen_iters"]]     # only the chosen bank, on
    for a, b in ((obs.T, ref.T), (obs.tau, ref.tau)):
        sa, sb = a.state_dict(), b.state_dict()
        assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_regress_options_and_systems_with_inputs_are_refused():
    from kkl_casadi.kkl.regress import train_regression_kkl
    from kkl_casadi.options import resolve_regress_options
    for bad, match in (({"rate_scales": []}, "rate_scales"), ({"rate_ratio": 1.0}, "rate_ratio"),
                       ({"screen_iters": 99, "iters": 10}, "screen_iters"),
                       ({"dtype": "float16"}, "dtype"), ({"nope": 1}, "unknown")):
        with pytest.raises(ConfigError, match=match):
            resolve_regress_options("quick", bad)
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    sysm = systems.SymbolicSystem(x, -x + u, x, u=u, domain=([-2.0], [2.0]),
                                  input_domain=([-1.0], [1.0]))
    with pytest.raises(ConfigError, match="known inputs"):
        train_regression_kkl(sysm, preset="smoke", progress=False)


def test_a_plant_at_rest_within_the_horizon_takes_its_rate_from_the_whole_probe(tmp_path):
    """ẋ₁ = x₂, ẋ₂ = −9x₁ − 6x₂ (critically damped, rate 3 /s): over the second half of the
    protocol's 30 s its output is below 1e-17, so ω comes from the whole of the probe
    trajectories (the decay of t·e^{−3t} and e^{−3t}: between 1 and 6 /s)."""
    from kkl_casadi.kkl.regress import train_regression_kkl
    x = ca.SX.sym("x", 2)
    sysm = systems.SymbolicSystem(x, ca.vertcat(x[1], -9 * x[0] - 6 * x[1]), x[0],
                                  domain=([-3.0, -9.0], [3.0, 9.0]), name="damped",
                                  init_box=([-1.0, -1.0], [1.0, 1.0]))
    _, m = train_regression_kkl(sysm, preset="smoke", seed=0, options=_SMOKE,
                                evaluation=_EVAL, progress=False)
    assert 1.0 < m["omega"] < 6.0
