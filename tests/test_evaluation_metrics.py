"""Monte-Carlo metrics (kkl_casadi.metrics)."""

import math

import numpy as np
import pytest
import torch

from kkl_casadi.errors import ConfigError, DataError, InputTypeError
from kkl_casadi.evaluation.metrics import (bootstrap_rmse_ci, convergence_time_median,
                                           convergence_times, diverged_count, evaluate_observers,
                                           observed_contraction, observer_metrics,
                                           per_trajectory_mse, rmse)
from kkl_casadi.evaluation.baselines import EKF, Observer, OpenLoop
from kkl_casadi.evaluation.protocol import DEFAULT_PROTOCOL, Protocol
from kkl_casadi.systems import van_der_pol


def test_rmse_hand_computed():
    t = np.arange(31.0)                      # t = 0 .. 30 s, window [15, 30] has 16 samples
    x = np.zeros((2, 31, 2))
    xh = np.zeros((2, 31, 2))
    xh[0, :, :] = [3.0, 4.0]                  # |e|^2 = 25 everywhere
    xh[1, :15] = 1e6                          # huge error, but only before t = 15
    xh[1, 15:] = [0.0, 1.0]                   # |e|^2 = 1 in the window
    assert per_trajectory_mse(x, xh, t).tolist() == [25.0, 1.0]
    assert rmse(x, xh, t) == pytest.approx(math.sqrt(13.0), rel=1e-15)
    # window boundaries are inclusive: t = 15 counts
    xh2 = xh.copy()
    xh2[1, 15] = [0.0, 5.0]                   # sample at exactly t = 15: |e|^2 = 25
    assert per_trajectory_mse(x, xh2, t)[1] == pytest.approx((25.0 + 15 * 1.0) / 16, rel=1e-15)
    assert rmse(x, xh, t, t_window=(0, 30)) == pytest.approx(
        math.sqrt((25.0 + (15 * 2e12 + 16) / 31) / 2), rel=1e-12)
    xh3 = xh.copy()
    xh3[1, 20, 0] = np.nan
    assert rmse(x, xh3, t) == math.inf


def test_convergence_time_hand_computed():
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    e = np.array([[1.0, 0.4, 0.6, 0.3, 0.2],     # last excursion at t=2 -> converged at t=3
                  [0.1, 0.2, 0.3, 0.4, 0.49],    # always below -> t_0 = 0
                  [0.1, 0.1, 0.1, 0.1, 0.5],     # not below at the end (0.5 is not < 0.5)
                  [9.0, np.nan, 0.1, 0.1, 0.1]])  # NaN counts as not converged
    x = np.zeros((4, 5, 1))
    xh = e[..., None]
    ct = convergence_times(x, xh, t, 0.5)
    assert ct.tolist() == [3.0, 0.0, math.inf, 2.0]
    assert convergence_time_median(x, xh, t) == 2.5
    assert convergence_time_median(x[:3], xh[:3], t) == 3.0
    assert convergence_time_median(x[[0, 2]], xh[[0, 2]], t) == math.inf


def test_diverged_count():
    xh = np.zeros((4, 3, 2))
    xh[1, 2] = [60.0, 80.0]              # |x̂| = 100: not diverged (strict)
    xh[2, 1] = [60.0, 80.1]              # |x̂| > 100
    xh[3, 0, 1] = np.inf
    assert diverged_count(xh) == 2
    m = observer_metrics(np.zeros_like(xh[..., :]), np.nan_to_num(xh, posinf=0.0),
                         np.array([0.0, 1.0, 2.0]), t_window=(0, 2), n_boot=10)
    assert m["diverged"] == 1


def test_bootstrap_interval():
    rng = np.random.default_rng(0)
    mse = rng.lognormal(mean=-3.0, sigma=0.7, size=400)
    lo, hi = bootstrap_rmse_ci(mse, n_boot=4000, seed=1)
    assert (lo, hi) == bootstrap_rmse_ci(mse, n_boot=4000, seed=1)
    assert lo < math.sqrt(mse.mean()) < hi
    # delta method: sd(sqrt(mean)) = sd(mse) / (sqrt(B) 2 sqrt(mean))
    se = mse.std() / math.sqrt(mse.size) / (2 * math.sqrt(mse.mean()))
    assert (hi - lo) / (2 * 1.959964 * se) == pytest.approx(1.0, abs=0.12)
    assert bootstrap_rmse_ci(np.full(10, 4.0), n_boot=50) == (2.0, 2.0)
    with pytest.raises(ConfigError):
        bootstrap_rmse_ci(mse, level=1.5)


class _Recorder(Observer):
    """Returns the truth-independent zero estimate and records what it was given."""

    def __init__(self):
        self.name = "recorder"
        self.seen = []

    def simulate(self, y, xhat0, dt):
        self.seen.append(y.clone())
        return torch.zeros(y.shape[0], y.shape[1] + 1, 2, dtype=y.dtype)


def test_evaluate_observers_tiny():
    vdp = van_der_pol()
    rec = _Recorder()
    obs = {"ekf": EKF(vdp), "open_loop": OpenLoop(vdp), "zero": rec}
    kw = dict(n_traj=4, seed=3, dt=0.01, horizon=2.0, t_window=(1.0, 2.0), n_boot=50,
              progress=False)
    res = evaluate_observers(vdp, obs, ("M", "W"), **kw)
    block, runs = res
    assert set(block) == {"protocol", "M", "W"}
    for k in ("M", "W"):
        assert set(block[k]) == {"ekf", "open_loop", "zero"}
        run = runs[k]
        for name, m in block[k].items():
            assert {"rmse", "conv_time_median", "diverged", "rmse_ci"} <= set(m)
            xh = run.estimates[name]
            assert m["rmse"] == rmse(run.plant.x, xh, run.plant.t, (1.0, 2.0))
        # the zero estimate: RMSE = RMS of the true state over the window
        xw = run.plant.x[:, 100:].numpy()
        assert block[k]["zero"]["rmse"] == pytest.approx(
            math.sqrt(np.mean(np.sum(xw ** 2, -1))), rel=1e-12)
    # every observer ran once, on the y of every test stacked along the batch
    assert len(rec.seen) == 1
    assert torch.equal(rec.seen[0], torch.cat([runs["M"].plant.y, runs["W"].plant.y]))
    # same x0 and xhat0 in both tests, different noise
    assert torch.equal(runs["M"].plant.x[:, 0], runs["W"].plant.x[:, 0])
    assert torch.equal(runs["M"].xhat0, runs["W"].xhat0)
    # reproducible, and the same estimates when Test M runs alone (a batch of 4, not 8)
    res2 = evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", **kw)
    assert torch.equal(res2.runs["M"].estimates["ekf"], runs["M"].estimates["ekf"])
    assert res2.block["M"]["ekf"]["rmse"] == block["M"]["ekf"]["rmse"]


def test_evaluate_observers_bad_input():
    vdp = van_der_pol()

    class Wrong(Observer):
        name = "wrong"

        def simulate(self, y, xhat0, dt):
            return torch.zeros(y.shape[0], y.shape[1] - 1, 2, dtype=y.dtype)  # one sample short

    kw = dict(n_traj=2, horizon=0.5, t_window=(0.0, 0.5), progress=False, n_boot=10)
    with pytest.raises(DataError):
        evaluate_observers(vdp, {"wrong": Wrong()}, "M", **kw)
    with pytest.raises(ConfigError):
        evaluate_observers(vdp, {}, "M", **kw)
    with pytest.raises(ConfigError):
        evaluate_observers(vdp, {"x": object()}, "M", **kw)
    with pytest.raises(ConfigError):
        evaluate_observers(vdp, {"ekf": EKF(vdp)}, "Q", **kw)
    with pytest.raises(ConfigError):
        evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", n_traj=2, horizon=0.5,
                           t_window=(15.0, 30.0), progress=False)
    with pytest.raises(DataError):
        rmse(np.zeros((2, 5, 2)), np.zeros((2, 4, 2)), np.arange(5.0))


def test_evaluate_observers_protocol_equals_keywords():
    vdp = van_der_pol()
    opts = dict(n_traj=3, seed=2, dt=0.02, horizon=1.0, t_window=(0.5, 1.0), threshold=0.2,
                div_bound=50.0, n_boot=20, ci_level=0.9)
    by_kw = evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", progress=False, **opts)
    by_protocol = evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", progress=False,
                                     protocol=Protocol(**opts))
    # a keyword overrides the protocol's field
    mixed = evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", progress=False,
                               protocol=Protocol(**dict(opts, seed=9, n_boot=5)), seed=2,
                               n_boot=20)
    for res in (by_protocol, mixed):
        assert res.block["protocol"] == by_kw.block["protocol"]
        assert torch.equal(res.runs["M"].estimates["ekf"], by_kw.runs["M"].estimates["ekf"])
        m, ref = dict(res.block["M"]["ekf"]), dict(by_kw.block["M"]["ekf"])
        m.pop("sim_seconds"), ref.pop("sim_seconds")
        assert m == ref
    # the defaults are the protocol's, under the block's key names
    d = Protocol()
    assert DEFAULT_PROTOCOL == {"dt": d.dt, "horizon": d.horizon, "n_traj": d.n_traj,
                                "t_window": d.t_window, "conv_threshold": d.threshold,
                                "div_bound": d.div_bound, "n_boot": d.n_boot,
                                "ci_level": d.ci_level}
    assert Protocol.from_dict({"n_traj": 3}) == Protocol().replace(n_traj=3)
    # an unknown field is a ConfigError, not silently ignored
    with pytest.raises(ConfigError, match="unknown protocol option.*'n_trajs'"):
        evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", n_trajs=3, progress=False)
    with pytest.raises(ConfigError, match="'t_windows'"):
        Protocol().replace(t_windows=(0.0, 1.0))
    with pytest.raises(ConfigError, match="'noise'"):
        Protocol.from_dict({"noise": 0.1})
    with pytest.raises(InputTypeError):
        evaluate_observers(vdp, {"ekf": EKF(vdp)}, "M", protocol=opts, progress=False)


def test_a_plants_own_protocol_is_the_evaluations_default():
    """A system's protocol= replaces the standard grid and noise levels; the caller's fields
    still override it; the measurement noise has the plant's level (its sample std, an
    independent estimate, within 10 %)."""
    import casadi as ca

    from kkl_casadi import SymbolicSystem
    from kkl_casadi.errors import SystemDefinitionError
    x = ca.SX.sym("x", 2)
    f = ca.vertcat(x[1], -x[0] - 0.3 * x[1])
    own = dict(dt=0.02, horizon=4.0, t_window=(2.0, 4.0), sigma_v=0.05, sigma_w=0.4)
    s = SymbolicSystem(x, f, x[0], domain=([-3, -3], [3, 3]), protocol=own)
    ev = evaluate_observers(s, {"ekf": EKF(s)}, ("M", "W"), n_traj=20, progress=False,
                            keep_trajectories=True)
    p = ev.block["protocol"]
    assert (p["dt"], p["horizon"], p["t_window"]) == (0.02, 4.0, [2.0, 4.0])
    assert ev.runs["M"].plant.y.shape[1] == 201
    assert p["tests"]["M"]["sigma_v"] == 0.05 and p["tests"]["W"]["sigma_w"] == 0.4
    assert p["tests"]["M"]["sigma_w"] == 0.0 and p["tests"]["W"]["sigma_v"] == 0.0
    v = ev.runs["M"].plant.y - ev.runs["M"].plant.y_clean
    assert float(v.std()) == pytest.approx(0.05, rel=0.1)
    w = ev.runs["W"].plant.w
    assert float(w.std()) == pytest.approx(0.4, rel=0.1)
    # the caller's protocol and fields win
    ev2 = evaluate_observers(s, {"ekf": EKF(s)}, "M", n_traj=2, dt=0.01, progress=False)
    assert ev2.block["protocol"]["dt"] == 0.01 and ev2.block["protocol"]["horizon"] == 4.0
    ev3 = evaluate_observers(s, {"ekf": EKF(s)}, "M", protocol=Protocol(n_traj=2, horizon=1.0,
                             t_window=(0.5, 1.0)), progress=False)
    assert ev3.block["protocol"]["dt"] == 0.01
    assert ev3.block["protocol"]["tests"]["M"]["sigma_v"] == 0.5
    for bad, match in ((dict(dtt=1), "unknown option"), (dict(dt=-1), "positive"),
                       (dict(t_window=(5, 40)), "within the horizon"),
                       (dict(n_traj=5), "unknown option")):
        with pytest.raises(SystemDefinitionError, match=match):
            SymbolicSystem(x, f, x[0], domain=([-3, -3], [3, 3]), protocol=bad)


def test_errors_of_periodic_states_are_taken_modulo_two_pi():
    """An estimate off by whole turns in a periodic state scores as its remainder; the other
    states are untouched (the same numbers as the hand-computed RMSE)."""
    from kkl_casadi.evaluation.metrics import wrap_periodic
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
    d = 0.1 * torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
    turns = torch.randint(-3, 4, (4, 50), generator=g).to(torch.float64)
    xh = x + d
    xh[..., 1] += 2 * math.pi * turns
    w = wrap_periodic(x, xh, (1,))
    assert torch.allclose(w, x + d, atol=1e-12)
    t = torch.arange(50, dtype=torch.float64) * 0.1
    m = observer_metrics(x, w, t, t_window=(0.0, 5.0), n_boot=10)
    assert m["rmse"] == pytest.approx(float(torch.sqrt((d ** 2).sum(-1).mean())), rel=1e-12)
    assert torch.equal(wrap_periodic(x, xh, ()), xh)
    # a trajectory whose periodic state blows up stays diverged: wrapping hides nothing
    xh[2, 30:, 1] = 1e4
    w = wrap_periodic(x, xh, (1,), div_bound=100.0)
    assert torch.equal(w[2], xh[2]) and torch.allclose(w[0], x[0] + d[0], atol=1e-12)
    assert observer_metrics(x, w, t, t_window=(0.0, 5.0), n_boot=10)["diverged"] == 1


class _LinearLatent:
    """ż = D z + b y: contracting with rate min(-eig D) in the Euclidean metric."""

    def __init__(self, D):
        self.D = torch.tensor(D, dtype=torch.float64)

    def simulate_latent(self, y, z0, dt):
        from kkl_casadi.integrate import rollout
        return rollout(lambda z, yk: z @ self.D.T + yk, z0, y.expand(-1, -1, z0.shape[1]), dt)

    def certificate(self):
        return torch.eye(self.D.shape[0], dtype=torch.float64), 1.0


def test_observed_contraction_linear_latent():
    obs = _LinearLatent([[-1.0, 0.0], [0.0, -3.0]])
    y = torch.randn(3, 400, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    z0a = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=torch.float64)
    z0b = torch.zeros(3, 2, dtype=torch.float64)
    out = observed_contraction(obs, y, z0a, z0b, 0.01)
    assert out["certified_rate"] == 1.0
    # first trajectory decays exactly like e^{-t}, second like e^{-3t} (RK4: rel err < 1e-8)
    assert out["observed_rate_min"] == pytest.approx(1.0, rel=1e-8)
    assert out["bound_holds"] is True
    assert out["max_bound_ratio"] == pytest.approx(1.0, abs=1e-8)
    d = out["d"]
    assert d[1, 100] == pytest.approx(math.exp(-3.0), rel=1e-7)
    ah = 0.03  # RK4 amplification of z' = -3 z over one step, exactly
    g = 1 - ah + ah ** 2 / 2 - ah ** 3 / 6 + ah ** 4 / 24
    assert d[1, 100] == pytest.approx(g ** 100, rel=1e-12)
    # a claimed rate larger than the true one is caught
    bad = observed_contraction(obs, y, z0a, z0b, 0.01, certificate=(None, 2.0))
    assert bad["bound_holds"] is False
    with pytest.raises(DataError):
        observed_contraction(obs, y, z0a, z0a, 0.01)
    with pytest.raises(ConfigError):
        observed_contraction(object(), y, z0a, z0b, 0.01)


def test_plant_trajectories_that_blow_up_are_left_out_of_every_score():
    """ẋ = x² − x: from x₀ < 1 it decays to 0, above 1 it escapes in finite time. Under Test
    W's process noise some trajectories cross 1 and become non-finite; they are left out of
    every test (the same initial states), counted per test, and the others scored."""
    import casadi as ca

    from kkl_casadi.evaluation.metrics import evaluate_observers
    from kkl_casadi.systems import SymbolicSystem
    x = ca.SX.sym("x", 1)
    sysm = SymbolicSystem(x, x ** 2 - x, x, domain=([-2.0], [2.0]), name="escape",
                          init_box=([0.0], [0.9]))
    obs = {"open_loop": OpenLoop(sysm)}
    kw = dict(n_traj=40, seed=3, horizon=6.0, t_window=(3.0, 6.0), n_boot=1, progress=False)
    ev = evaluate_observers(sysm, obs, test=("M", "W"), sigma_w=4.0, **kw)
    pro = ev.block["protocol"]
    assert pro["plant_nonfinite"]["M"] == 0 and pro["plant_nonfinite"]["W"] > 0
    kept = pro["n_traj_scored"]
    assert kept == 40 - pro["plant_nonfinite"]["W"]
    for test in ("M", "W"):
        run = ev.runs[test]
        assert run.plant.x.shape[0] == kept and torch.isfinite(run.plant.x).all()
        assert math.isfinite(ev.block[test]["open_loop"]["rmse"])
    # the M trajectories kept are those of the same initial states: the first samples agree
    torch.testing.assert_close(ev.runs["M"].plant.x[:, 0], ev.runs["W"].plant.x[:, 0])
    assert torch.equal(ev.runs["M"].xhat0, ev.runs["W"].xhat0) and len(ev.runs["M"].xhat0) == kept
    with pytest.raises(DataError, match="every plant trajectory became non-finite"):
        evaluate_observers(sysm, obs, test=("W",), sigma_w=200.0, **kw)
