"""Issue 42: observers on recorded data — irregular sample times checked against independent
references (filterpy's Kalman filter, scipy's solve_ivp), the online unwrapping of a measured
angle, and ``kkl-casadi estimate`` / ``kkl_casadi.estimate`` on a simulated Qube-Servo 2
recording (its own jittered sample times, the pendulum angle wrapped at ±π as the encoder
gives it)."""

import json
import math

import numpy as np
import pytest
import scipy.integrate
import torch

import kkl_casadi
from kkl_casadi import systems
from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, OpenLoop
from kkl_casadi.evaluation.mhe import MHE
from kkl_casadi.evaluation.recorded import initial_guess, measured_states, unwrap_outputs
from kkl_casadi.job import cli, pipeline
from kkl_casadi.observer import sample_steps

A_LIN = np.array([[0.0, 1.0], [-2.0, -0.5]])
C_LIN = np.array([[1.0, 0.0]])
Q_LIN = np.diag([1.0, 0.5])
R_LIN = np.array([[0.3]])


def _jittered_times(n, dt, seed, t0=0.0):
    rng = np.random.default_rng(seed)
    return t0 + np.concatenate([[0.0], np.cumsum(dt * rng.uniform(0.9, 1.1, n - 1))])


# ------------------------------------------------------------------ irregular sample times
def test_sample_steps_checks_the_steps():
    assert sample_steps(0.01, 5) == 0.01
    assert sample_steps(np.array([0.1, 0.2]), 3) == [0.1, 0.2]
    assert sample_steps(torch.tensor([0.1, 0.2]), 3) == pytest.approx([0.1, 0.2])
    for bad, match in ((0.0, "positive"), (True, "positive"), ([0.1, 0.2], "3 for 4"),
                       ([0.1, -0.1, 0.1], "step 1"), ([0.1, float("nan"), 0.1], "step 1")):
        with pytest.raises(DataError, match=match):
            sample_steps(bad, 4)
    with pytest.raises(DataError, match="one sample has no step"):
        sample_steps([], 1)


def test_sampled_filters_with_irregular_steps_are_filterpys_kalman_filter():
    """On a linear plant the sampled-data EKF is the Kalman filter of the RK4 transition
    matrix Φ_k = Σ_{m≤4} (A h_k)^m / m!, with Q_d = Q h_k and R_d = R / h_k of each step
    (the update at t_k weighed with the step that follows it, the last with the one
    before): filterpy's KalmanFilter, given those matrices step by step."""
    from filterpy.kalman import KalmanFilter
    lin = systems.linear(A_LIN, C_LIN, domain=([-5.0, -5.0], [5.0, 5.0]))
    t = _jittered_times(300, 0.02, seed=1)
    h = np.diff(t)
    rng = np.random.default_rng(2)
    y = np.sin(1.3 * t)[:, None] + 0.3 * rng.standard_normal((t.size, 1))
    x0 = np.array([1.0, -0.5])
    xh = EKF(lin, Q_LIN, R_LIN).simulate(torch.tensor(y[None]), torch.tensor(x0[None]), h)
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P, kf.H = x0.copy(), np.eye(2), C_LIN
    ref = []
    for k in range(t.size):
        hk = h[min(k, h.size - 1)]
        kf.update(y[k], R=R_LIN / hk)
        ref.append(kf.x.copy())
        if k + 1 < t.size:
            Ah = A_LIN * h[k]
            Phi = np.eye(2) + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
            kf.predict(F=Phi, Q=Q_LIN * h[k])
    np.testing.assert_allclose(xh[0].numpy(), np.array(ref), rtol=0, atol=1e-10)
    # the UKF too: the unscented transform is exact on a linear plant
    xu = UKF(lin, Q_LIN, R_LIN).simulate(torch.tensor(y[None]), torch.tensor(x0[None]), h)
    np.testing.assert_allclose(xu[0].numpy(), np.array(ref), rtol=0, atol=1e-9)


@pytest.mark.parametrize("cls", [OpenLoop, EKFContinuous])
def test_continuous_observers_step_by_the_recorded_times(cls):
    """Open loop (x̂' = f(x̂)) and the continuous EKF (x̂, S jointly, y linear between the
    samples) on Van der Pol at jittered times against scipy's solve_ivp of the same ODE at
    those times (y interpolated linearly)."""
    vdp = systems.van_der_pol()
    t = _jittered_times(200, 0.02, seed=3)
    y = (2.0 * np.cos(t) + 0.1 * np.sin(7 * t))[:, None]
    x0 = np.array([1.5, -0.5])
    obs = cls(vdp) if cls is OpenLoop else cls(vdp, 1.0, 1.0)
    xh = obs.simulate(torch.tensor(y[None]), torch.tensor(x0[None]), np.diff(t))[0].numpy()
    f = lambda x: np.array(vdp.f(x)).ravel()               # noqa: E731
    C = np.array(vdp.C(np.zeros(2)))

    if cls is OpenLoop:
        rhs, z0 = (lambda s, z: f(z)), x0
    else:
        def rhs(s, z):
            x, S = z[:2], z[2:].reshape(2, 2)
            yk = np.interp(s, t, y[:, 0])
            A = np.array(vdp.A(x))
            dx = f(x) + S @ C.T @ (np.array([yk]) - C @ x)
            dS = A @ S + S @ A.T + np.eye(2) - S @ C.T @ C @ S
            return np.concatenate([dx, dS.ravel()])
        z0 = np.concatenate([x0, np.eye(2).ravel()])
    sol = scipy.integrate.solve_ivp(rhs, (t[0], t[-1]), z0, t_eval=t, rtol=1e-10, atol=1e-12,
                                    max_step=0.005)
    np.testing.assert_allclose(xh, sol.y[:2].T, rtol=0, atol=2e-6)


def test_mhe_refuses_irregular_steps():
    vdp = systems.van_der_pol()
    t = _jittered_times(5, 0.01, seed=0)
    with pytest.raises(ConfigError, match="one sample period"):
        MHE(vdp, horizon=3).simulate(torch.zeros(1, 5, 1, dtype=torch.float64),
                                     torch.zeros(1, 2, dtype=torch.float64), np.diff(t))


# ------------------------------------------------------------------ angles and the guess
def test_measured_states_and_the_initial_guess():
    qube, theta = systems.get_system("qube_servo2"), systems.get_system("qube_servo2_theta")
    assert measured_states(qube) == {0: 0, 1: 1} and measured_states(theta) == {0: 0}
    assert measured_states(systems.quadruple_tank()) == {}      # y = h/2: no state measured
    # the hanging rest, with the arm angle of the first sample
    np.testing.assert_array_equal(initial_guess(theta, np.array([0.3])),
                                  [0.3, math.pi, 0.0, 0.0])
    np.testing.assert_array_equal(initial_guess(qube, np.array([0.3, 2.0])),
                                  [0.3, 2.0, 0.0, 0.0])
    np.testing.assert_array_equal(initial_guess(theta, None, x0=[1, 2, 3, 4]), [1, 2, 3, 4])
    with pytest.raises(DataError, match="shape"):
        initial_guess(theta, None, x0=[1, 2])


def test_an_angle_wrapped_at_the_seam_gives_the_same_estimates():
    """The encoder's α, wrapped to [−π, π) around the hanging rest (the seam), is unwrapped
    online into the model's branch: the EKF's estimates equal those from the continuous α."""
    qube = systems.get_system("qube_servo2")
    t = _jittered_times(400, 0.004, seed=4)
    alpha = math.pi + 1.2 * np.exp(-0.3 * t) * np.cos(16 * t)    # swings across π
    y = np.stack([0.1 * np.sin(3 * t), alpha], -1)
    wrapped = y.copy()
    wrapped[:, 1] = (alpha + math.pi) % (2 * math.pi) - math.pi
    assert np.abs(np.diff(wrapped[:, 1])).max() > 6.0            # it does cross the seam
    np.testing.assert_allclose(unwrap_outputs(qube, wrapped), y, atol=1e-12)
    obs = {"ekf": EKF(qube, 1.0, 1e-3)}
    a = kkl_casadi.estimate(obs, t, wrapped)
    b = kkl_casadi.estimate(obs, t, y)
    np.testing.assert_allclose(a.xhat["ekf"], b.xhat["ekf"], atol=1e-9)
    assert a.x0[1] == pytest.approx(alpha[0])


# ------------------------------------------------------------------ a simulated recording
def _simulated_recording(system, n=2500, seed=7):
    """The plant integrated by scipy at jittered times about 4 ms apart (12.5 s), the arm
    angle with encoder-sized noise, α as the encoder gives it (wrapped to [−π, π))."""
    t = _jittered_times(n, 0.004, seed=seed, t0=3.0)
    x0 = np.array([0.2, math.pi - 1.4, 0.0, 0.0])
    f = lambda s, x: np.array(system.f(x)).ravel()            # noqa: E731
    sol = scipy.integrate.solve_ivp(f, (t[0], t[-1]), x0, t_eval=t, rtol=1e-10, atol=1e-10)
    x = sol.y.T
    rng = np.random.default_rng(seed)
    theta = x[:, 0] + 1e-3 * rng.standard_normal(n)
    alpha_raw = (x[:, 1] + math.pi) % (2 * math.pi) - math.pi
    return t, x, theta, alpha_raw


@pytest.fixture(scope="module")
def qube_run(tmp_path_factory):
    """A smoke run of qube_servo2_theta (its evaluation skipped: estimate reads only the
    checkpoints and run.json) with weights for an encoder."""
    root = tmp_path_factory.mktemp("qube")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "_evaluate", lambda *args, **kwargs: {})
        pipeline.run("qube_servo2_theta", preset="smoke", jobs=1, progress=False,
                     out=root / "run", compare_R=False, Q=[[1e-4, 0, 0, 0], [0, 1e-4, 0, 0],
                                                          [0, 0, 10, 0], [0, 0, 0, 10]],
                     R=1e-6)
    qube = systems.get_system("qube_servo2_theta")
    t, x, theta, alpha_raw = _simulated_recording(qube)
    csv = root / "recording.csv"
    cols = np.stack([t, theta, alpha_raw, x[:, 2], x[:, 3]], -1)
    np.savetxt(csv, cols, delimiter=",", header="time,theta,alpha,theta_dot,alpha_dot",
               comments="")
    return root / "run", csv, t, x


def test_estimate_command_on_a_simulated_qube_recording(qube_run, tmp_path, capsys):
    run, csv, t, x = qube_run
    out = tmp_path / "est"
    # the references named as states, one of them as STATE=COLUMN
    assert cli.main(["estimate", str(run), "--data", str(csv), "--out", str(out), "--quiet",
                     "--reference", "theta,alpha=alpha,theta_dot,alpha_dot"]) == 0
    printed = capsys.readouterr().out
    assert "RMSE over t in" in printed and "ekf" in printed
    assert sorted(p.name for p in out.iterdir()) == ["estimate.json", "estimate.png",
                                                     "estimates.csv", "report.md"]
    names = ["kkl_opt_latent", "kkl_opt", "kkl_contract", "kkl_heuristic", "kkl_regress",
             "ekf", "ukf", "pgain"]
    states = ["theta", "alpha", "theta_dot", "alpha_dot"]
    header = (out / "estimates.csv").read_text().splitlines()[0].split(",")
    assert header == ["time", "theta"] + [f"{o}:{s}" for o in names for s in states]
    table = np.loadtxt(out / "estimates.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:, 0], t, rtol=1e-9)
    rec = json.loads((out / "estimate.json").read_text())
    assert rec["observers"] == names and rec["references"] == states
    assert rec["window"] == pytest.approx([t[0] + 2.0, t[-1]])
    # the scores from the written estimates and the recorded columns (the noisy θ, the
    # wrapped α), errors of the angles taken on the circle (an independent formula: the
    # argument of e^{i e})
    data = np.loadtxt(csv, delimiter=",", skiprows=1)
    m = t >= t[0] + 2.0
    for o in ("ekf", "kkl_opt"):
        for j, s in enumerate(states):
            e = table[m, header.index(f"{o}:{s}")] - data[m, 1 + j]
            if s in ("theta", "alpha"):
                e = np.angle(np.exp(1j * e))
            assert rec["rmse"][o][s] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-6)
    # the EKF, stepping by the recorded times, finds the hidden angle from the arm alone
    assert rec["rmse"]["ekf"]["alpha"] < 0.05 and rec["held"]["ekf"]["alpha"]
    assert rec["yardstick"]["alpha"]["filter"] in ("ekf", "ukf")


def test_estimate_function_takes_numpy_and_torch(qube_run):
    run, csv, t, x = qube_run
    n = 700                                    # 2.8 s of the recording
    t, x = t[:n], x[:n]
    y = np.loadtxt(csv, delimiter=",", skiprows=1)[:n, 1]
    a = kkl_casadi.estimate(run, t, y, variant="kkl_opt", reference={"alpha": x[:, 1]})
    b = kkl_casadi.estimate(str(run), torch.tensor(t), torch.tensor(y)[:, None],
                            variant="kkl_opt")
    assert list(a.xhat) == ["kkl_opt", "ekf", "ukf", "pgain"]
    for k in a.xhat:
        np.testing.assert_allclose(a.xhat[k], b.xhat[k], rtol=0, atol=1e-12)
    assert a.scores["window"] == pytest.approx([t[0] + 2, t[-1]]) and b.scores is None
    e = np.angle(np.exp(1j * (a.xhat["ekf"][:, 1] - x[:, 1])))[t >= t[0] + 2]
    assert a.scores["rmse"]["ekf"]["alpha"] == pytest.approx(np.sqrt(np.mean(e ** 2)))


def test_estimate_refuses_bad_recordings_before_writing(qube_run, tmp_path, capsys):
    run, csv, t, x = qube_run
    lines = csv.read_text().splitlines()
    cases = {
        "missing": (lines[0].replace("theta,", "arm,", 1), lines[1:], "no column 'theta'"),
        "nan": (lines[0], [lines[1], "nan" + lines[2][lines[2].index(","):]] + lines[3:],
                "not finite"),
        "time": (lines[0], [lines[2], lines[1]] + lines[3:], "does not increase"),
        "header": (None, lines[1:], "must name the columns"),
        "word": (lines[0], [lines[1].replace(lines[1].split(",")[1], "abc", 1)] + lines[2:],
                 "is not a number"),
    }
    for key, (head, body, match) in cases.items():
        bad = tmp_path / f"{key}.csv"
        bad.write_text("\n".join(([head] if head else []) + body) + "\n")
        out = tmp_path / f"out_{key}"
        assert cli.main(["estimate", str(run), "--data", str(bad), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], (key, err)
        assert not out.exists()
    for argv, match in ((["--window", "30:40"], "holds no sample"),
                        (["--reference", "omega"], "not a state"),
                        (["--y", "theta,alpha"], "1 output")):
        out = tmp_path / "out_opts"
        assert cli.main(["estimate", str(run), "--data", str(csv), "--out", str(out),
                         *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], (argv, err)
        assert not out.exists()
    with pytest.raises(DataError, match="not finite"):
        kkl_casadi.estimate({"ukf": UKF(systems.get_system("qube_servo2_theta"))}, t,
                            np.full(t.size, np.nan))


def test_read_csv_names_the_files_own_lines(tmp_path):
    from kkl_casadi.job.estimate import read_csv
    p = tmp_path / "r.csv"
    p.write_text("\ufefftime,theta\n0,1\n\n0.1,2\n", encoding="utf-8")   # a BOM, a blank line
    header, data = read_csv(p)
    assert header == ["time", "theta"]
    np.testing.assert_array_equal(data, [[0, 1], [0.1, 2]])
    p.write_text("time,theta\n0,1\n\n0.1,x\n")
    with pytest.raises(DataError, match="line 4, column 'theta': 'x' is not a number"):
        read_csv(p)
