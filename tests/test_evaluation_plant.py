"""Plant simulation of the evaluation protocol (kkl_casadi.evaluation.plant)."""

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.evaluation.plant import (TEST_M, TEST_W, NoiseSpec, draw_initial_states, get_test,
                                 n_steps_for, noise_seed, simulate_plant)
from kkl_casadi.systems import linear, van_der_pol

from helpers import NoJit


@pytest.fixture(scope="module")
def vdp():
    return van_der_pol()


def _vdp_rhs(t, x):
    return [x[1], (1 - x[0] ** 2) * x[1] - x[0]]


def _rk4_numpy(f, x, dt, n):
    out = [x]
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return np.array(out)


def test_noise_free_plant_matches_solve_ivp_and_numpy_rk4(vdp):
    x0 = torch.tensor([[1.5, -2.0], [-0.3, 0.7], [0.0, 2.5]], dtype=torch.float64)
    quiet = NoiseSpec("quiet")
    run = simulate_plant(vdp, x0, quiet, dt=0.01, horizon=3.0, seed=0)
    assert run.x.shape == (3, 301, 2) and run.y.shape == (3, 301, 1)
    assert run.n_steps == 300
    assert torch.equal(run.y, run.x[:, :, :1])              # y_k = h(x_k) at every sample
    t = run.t.numpy()
    assert np.allclose(t, 0.01 * np.arange(301), atol=0, rtol=1e-15)
    for i in range(3):
        ref = solve_ivp(_vdp_rhs, (0, 3.0), x0[i].numpy(), t_eval=t, rtol=1e-13, atol=1e-13,
                        method="DOP853")
        # the protocol's plant: 10 RK4 substeps per sample, far below any estimator's step
        err = np.max(np.abs(run.x[i].numpy() - ref.y.T))
        assert err < 1e-11, err
        one = simulate_plant(vdp, x0[i:i + 1], quiet, dt=0.01, horizon=3.0, substeps=1)
        err1 = np.max(np.abs(one.x[0].numpy() - ref.y.T))
        assert err1 < 5e-8 and err1 / err > 1e3   # fourth order: 10⁴ for 10 substeps, to the floor
        rk = _rk4_numpy(lambda x: np.array(_vdp_rhs(0, x)), x0[i].numpy(), 0.001, 3000)
        assert np.max(np.abs(run.x[i].numpy() - rk[::10])) < 1e-12
        # fourth order: halving dt divides the global error of one step per sample by ~16
        half = simulate_plant(vdp, x0[i:i + 1], quiet, dt=0.005, horizon=3.0, substeps=1)
        err2 = np.max(np.abs(half.x[0, ::2].numpy() - ref.y.T))
        assert 12 < err1 / err2 < 20


def test_process_noise_is_held_over_each_step_and_added_to_drift(vdp):
    x0 = torch.tensor([[0.5, 0.5], [1.0, -1.0]], dtype=torch.float64)
    run = simulate_plant(vdp, x0, TEST_W, dt=0.05, n_steps=40, seed=3, substeps=4)
    assert torch.equal(run.v, torch.zeros_like(run.v))
    assert torch.equal(run.y, run.y_clean)
    assert run.w.shape == (2, 40, 2)                        # one draw per sample interval
    for i in range(2):
        x = x0[i].numpy()
        for k in range(40):
            wk = run.w[i, k].numpy()
            x = _rk4_numpy(lambda z: np.array(_vdp_rhs(0, z)) + wk, x, 0.0125, 4)[-1]
            assert np.max(np.abs(run.x[i, k + 1].numpy() - x)) < 1e-12


def test_seeds_reproduce_bit_for_bit(vdp):
    x0, xh0 = draw_initial_states(vdp, 5, seed=11)
    x0b, xh0b = draw_initial_states(vdp, 5, seed=11)
    assert torch.equal(x0, x0b) and torch.equal(xh0, xh0b)
    assert not torch.equal(x0, xh0)
    a = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=50, seed=7)
    b = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=50, seed=7)
    c = simulate_plant(vdp, x0, "M", dt=0.01, n_steps=50, seed=8)
    assert torch.equal(a.x, b.x) and torch.equal(a.y, b.y)
    assert not torch.equal(a.y, c.y)
    # noise streams depend only on the seed, not on the sigmas (common random numbers)
    w = simulate_plant(vdp, x0, "W", dt=0.01, n_steps=50, seed=7)
    gen = torch.Generator().manual_seed(7)
    ew = torch.randn((5, 50, 2), generator=gen, dtype=torch.float64)
    ev = torch.randn((5, 51, 1), generator=gen, dtype=torch.float64)
    assert torch.equal(w.w, 0.25 * ew) and torch.equal(a.v, 0.5 * ev)
    assert noise_seed(0, "M") != noise_seed(0, "W") and noise_seed(0, "M") == noise_seed(0, "M")


def test_noise_statistics(vdp):
    x0 = torch.zeros(200, 2, dtype=torch.float64)
    m = simulate_plant(vdp, x0, TEST_M, dt=0.01, n_steps=500, seed=1)
    v = m.v.numpy().ravel()
    n = v.size
    assert abs(v.mean()) < 4 * 0.5 / np.sqrt(n)
    assert abs(v.std() / 0.5 - 1) < 4 / np.sqrt(2 * n)
    assert torch.equal(m.w, torch.zeros_like(m.w))
    assert torch.allclose(m.y - m.y_clean, m.v, atol=1e-15, rtol=0)
    w = simulate_plant(vdp, x0, TEST_W, dt=0.01, n_steps=500, seed=2).w.numpy()
    assert abs(w.std() / 0.25 - 1) < 4 / np.sqrt(2 * w.size)
    # independent components and samples: correlation between x1/x2 noise and lag-1
    c12 = np.corrcoef(w[..., 0].ravel(), w[..., 1].ravel())[0, 1]
    lag = np.corrcoef(w[:, 1:, 0].ravel(), w[:, :-1, 0].ravel())[0, 1]
    assert abs(c12) < 4 / np.sqrt(w[..., 0].size) and abs(lag) < 4 / np.sqrt(w[..., 0].size)


def test_initial_states_uniform_in_init_box(vdp):
    x0, xh0 = draw_initial_states(vdp, 4000, seed=0)
    lo, hi = vdp.init_box
    for pts in (x0, xh0):
        p = pts.numpy()
        assert np.all(p >= lo) and np.all(p <= hi)
        # uniform: mean at the centre, variance (hi - lo)^2 / 12
        assert np.all(np.abs(p.mean(0)) < 4 * (hi - lo) / np.sqrt(12 * 4000))
        assert np.allclose(p.var(0), (hi - lo) ** 2 / 12, rtol=0.06)
    assert abs(np.corrcoef(x0[:, 0], xh0[:, 0])[0, 1]) < 0.07


def test_user_system_without_init_box_uses_shrunk_domain():
    sys_ = linear([[0.0, 1.0], [-1.0, 0.0]], [[1.0, 0.0]], domain=([0.0, -4.0], [2.0, 4.0]))
    x0, _ = draw_initial_states(sys_, 2000, seed=1)
    p = x0.numpy()
    assert p[:, 0].min() >= 0.2 and p[:, 0].max() <= 1.8
    assert p[:, 1].min() >= -3.2 and p[:, 1].max() <= 3.2
    assert p[:, 1].max() > 3.1 and p[:, 1].min() < -3.1


def test_out_of_domain_trajectories_are_flagged_not_dropped():
    unstable = linear([[1.0]], [[1.0]], domain=([-2.0], [2.0]))
    x0 = torch.tensor([[1.0], [0.0], [-1.5]], dtype=torch.float64)
    run = simulate_plant(unstable, x0, NoiseSpec("q"), dt=0.01, horizon=1.0)
    assert run.x.shape[0] == 3
    assert run.left_domain.tolist() == [True, False, True]
    # x = x0 e^t leaves [-2, 2] at t = ln 2 (x0 = 1) and t = ln(4/3) (x0 = -1.5)
    k = int(np.ceil(np.log(2.0) / 0.01))
    assert abs(run.exit_time[0].item() - k * 0.01) < 1e-12
    assert run.exit_time[1].item() == float("inf")
    assert abs(run.exit_time[2].item() - np.ceil(np.log(4 / 3) / 0.01) * 0.01) < 1e-12
    assert run.summary()["left_domain"] == 2


def test_float32_and_tests():
    assert get_test("m") is TEST_M and get_test(TEST_W) is TEST_W
    sys_ = van_der_pol()
    x0 = torch.tensor([[1.0, 1.0]], dtype=torch.float32)
    run = simulate_plant(sys_, x0, "M", dt=0.01, n_steps=10)
    assert run.x.dtype == torch.float32 and run.y.dtype == torch.float32


def test_bad_input_gives_typed_errors(vdp):
    x0 = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(DataError):
        simulate_plant(vdp, torch.zeros(2, 3, dtype=torch.float64), "M", n_steps=3)
    with pytest.raises(DataError):
        simulate_plant(vdp, torch.tensor([[float("nan"), 0.0]]), "M", n_steps=3)
    with pytest.raises(DataError):
        simulate_plant(vdp, np.zeros((2, 2)), "M", n_steps=3)
    with pytest.raises(ConfigError):
        simulate_plant(vdp, x0, "Z", n_steps=3)
    with pytest.raises(ConfigError):
        simulate_plant(vdp, x0, "M", dt=0.03, horizon=1.0)
    with pytest.raises(ConfigError):
        simulate_plant(vdp, x0, "M", dt=-0.01, n_steps=3)
    with pytest.raises(ConfigError):
        NoiseSpec("bad", sigma_v=-1.0)
    with pytest.raises(ConfigError):
        NoiseSpec("bad", sigma_w=float("nan"))
    with pytest.raises(ConfigError):
        draw_initial_states(vdp, 0, seed=0)
    with pytest.raises(ConfigError):
        draw_initial_states(vdp, 3, seed=-1)
    assert n_steps_for(0.01, 30.0) == 3000


@pytest.mark.parametrize("name", ["vdp", "forced_vdp", "quadtank", "vdp_chain2"])
def test_compiled_casadi_engine_equals_the_torch_loop(name, monkeypatch):
    """The JIT-compiled CasADi interval (the system's own expressions) against the exported
    torch modules stepped in Python: the same RK4 steps, so float64 rounding apart (over
    several chunks of the accumulated interval, the last one shorter)."""
    from kkl_casadi import systems
    from kkl_casadi.evaluation import plant as plant_mod

    monkeypatch.setattr(plant_mod, "CHUNK", 64)

    s = systems.get_system(name)
    g = torch.Generator().manual_seed(1)
    x0, _ = draw_initial_states(s, 7, 5)
    u = None
    if s.nu:
        lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in s.input_domain)
        u = lo + (hi - lo) * torch.rand(7, 151, s.nu, generator=g, dtype=torch.float64)
    ref = simulate_plant(s, x0, "W", dt=0.02, horizon=3.0, seed=4, u=u, engine="torch",
                         warn_left=False)
    out = simulate_plant(s, x0, "W", dt=0.02, horizon=3.0, seed=4, u=u, engine="casadi",
                         warn_left=False)
    auto = simulate_plant(s, x0, "W", dt=0.02, horizon=3.0, seed=4, u=u, warn_left=False)
    scale = float(ref.x.abs().max())
    assert float((out.x - ref.x).abs().max()) <= 1e-12 * scale
    assert torch.equal(auto.x, out.x) and torch.equal(out.y - out.y_clean, ref.y - ref.y_clean)
    assert out.x.dtype == torch.float64 and out.x.shape == ref.x.shape


def test_engine_choice_and_refusals(vdp, monkeypatch):
    from kkl_casadi.evaluation import plant as plant_mod

    x0 = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    with pytest.raises(ConfigError, match="engine must be"):
        simulate_plant(vdp, x0, "N", dt=0.01, horizon=0.1, engine="numba")
    with pytest.raises(ConfigError, match="needs a SymbolicSystem"):
        simulate_plant(vdp.to_torch(), x0, "N", dt=0.01, horizon=0.1, engine="casadi")
    with pytest.raises(ConfigError, match="float64 arrays on the CPU"):
        simulate_plant(vdp, x0.float(), "N", dt=0.01, horizon=0.1, engine="casadi")
    # float32 (auto): the torch loop, in float32
    assert simulate_plant(vdp, x0.float(), "N", dt=0.01, horizon=0.1).x.dtype == torch.float32

    # no C compiler: auto falls back to the torch loop (same numbers), casadi says what to do
    ref = simulate_plant(vdp, x0, "W", dt=0.01, horizon=0.5, seed=2, engine="torch")
    monkeypatch.setattr(plant_mod, "_INTERVALS", {})
    monkeypatch.setattr(plant_mod, "ca", NoJit())
    fallback = simulate_plant(vdp, x0, "W", dt=0.01, horizon=0.5, seed=2)
    assert torch.equal(fallback.x, ref.x)
    with pytest.raises(ConfigError, match="cc: not found.*install it"):
        simulate_plant(vdp, x0, "W", dt=0.01, horizon=0.5, seed=2, engine="casadi")


def test_compiled_plants_are_not_confused_and_foreign_models_are_refused():
    """Two plants whose constants differ below CasADi's printed precision get their own
    compiled step; ``engine="casadi"`` with another plant's ``model=`` is refused, while
    ``"auto"`` integrates that model with torch; an empty batch works."""
    a, b = van_der_pol(1.5), van_der_pol(1.500004)
    x0 = torch.tensor([[1.0, 0.5], [-1.0, 2.0]], dtype=torch.float64)
    for s in (a, b):
        ref = simulate_plant(s, x0, "N", dt=0.01, horizon=2.0, engine="torch")
        out = simulate_plant(s, x0, "N", dt=0.01, horizon=2.0, engine="casadi")
        assert float((out.x - ref.x).abs().max()) <= 1e-12
    other = van_der_pol(2.0).to_torch()
    with pytest.raises(ConfigError, match="not the model= given"):
        simulate_plant(a, x0, "N", dt=0.01, horizon=0.5, model=other, engine="casadi")
    mixed = simulate_plant(a, x0, "N", dt=0.01, horizon=0.5, model=other)
    ref = simulate_plant(van_der_pol(2.0), x0, "N", dt=0.01, horizon=0.5, engine="torch")
    assert torch.equal(mixed.x, ref.x)
    empty = simulate_plant(a, x0[:0], "W", dt=0.01, horizon=0.5)
    assert empty.x.shape == (0, 51, 2)
