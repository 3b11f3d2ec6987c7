"""kkl_casadi.kkl.regress: the KKL observer with fixed filters, maps fitted by regression.

References: the matrix exponential of scipy (the filter's exact step), the discrete Sylvester
equation solved with numpy (the exact linear immersion), the closed form of the latent error.
"""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import torch

from kkl_casadi import systems
from kkl_casadi.errors import CheckpointError, ConfigError, DataError
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.plant import simulate_plant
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


def test_filter_outputs_is_the_exact_zero_order_hold_step():
    """Against expm([[F, G], [0, 0]] dt), the exact discretisation with y held."""
    rng = np.random.default_rng(0)
    f, g = filter_bank([0.3, 1.1, 4.0], ny=2)
    dt, K = 0.05, 40
    y = rng.standard_normal((3, K, 2))
    z0 = rng.standard_normal((3, f.size))
    z = filter_outputs(torch.from_numpy(y), torch.from_numpy(f), torch.from_numpy(g), dt,
                       torch.from_numpy(z0)).numpy()
    n, m = f.size, 2
    big = np.zeros((n + m, n + m))
    big[:n, :n], big[:n, n:] = np.diag(f), g
    E = scipy.linalg.expm(big * dt)
    Phi, Gam = E[:n, :n], E[:n, n:]
    ref = np.empty((3, K + 1, n))
    ref[:, 0] = z0
    for k in range(K):
        ref[:, k + 1] = ref[:, k] @ Phi.T + y[:, k] @ Gam.T
    np.testing.assert_allclose(z, ref, rtol=0, atol=1e-13)


def test_filtered_output_of_a_linear_plant_is_T_x():
    """On a linear plant the filter state tends to T x, T the solution of the discrete
    Sylvester equation T Φ = e^{F dt} T + Γ C (Φ the plant's RK4 step); the error left is
    e^{F t}(z_0 − T x_0), below 1e-12 after 40 s with λ ≥ 1."""
    sysm = _oscillator()
    dt = 0.01
    A = np.array([[0.0, 1.0], [-1.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    M = A * dt
    Phi = np.eye(2) + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24  # RK4 on ẋ = Ax
    f, g = filter_bank([1.0, 1.7, 2.5, 3.1, 4.4], ny=1)
    a = np.exp(f * dt)
    Gam = ((a - 1) / f)[:, None] * g
    n = f.size
    # vec(T Φ − diag(a) T) = (Φᵀ ⊗ I − I ⊗ diag(a)) vec(T) = vec(Γ C)
    lhs = np.kron(Phi.T, np.eye(n)) - np.kron(np.eye(2), np.diag(a))
    T = np.linalg.solve(lhs, (Gam @ C).reshape(-1, order="F")).reshape(n, 2, order="F")
    x0 = torch.tensor([[0.7, -0.2], [-0.4, 0.9]], dtype=torch.float64)
    tr = simulate_plant(sysm, x0, "N", dt=dt, horizon=60.0)
    z = filter_outputs(tr.y, torch.from_numpy(f), torch.from_numpy(g), dt,
                       torch.zeros(2, n, dtype=torch.float64)).numpy()
    x = tr.x.numpy()
    k0 = 4000
    np.testing.assert_allclose(z[:, k0:], x[:, k0:] @ T.T, rtol=0, atol=1e-12)
    assert np.abs(z[:, 10] - x[:, 10] @ T.T).max() > 1e-3   # the zero start is not T x_0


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
    t = dt * np.arange(301)[:, None]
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
    assert out.dtype == torch.float32 and out.shape == (2, 6, 2)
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
