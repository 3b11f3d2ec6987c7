"""Known inputs u(t) (kkl_casadi.evaluation.inputs): signals, checks, the driven plant and the
baselines driven by the same input."""

import json
import math

import casadi as ca
import numpy as np
import pytest
import torch

from kkl_casadi import SymbolicSystem, systems
from kkl_casadi.errors import ConfigError, DataError, SystemDefinitionError
from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, OpenLoop
from kkl_casadi.evaluation.inputs import Multisine, check_input, signal_from_dict
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.mhe import MHE
from kkl_casadi.evaluation.plant import simulate_plant

A = np.array([[0.0, 1.0], [-2.0, -0.3]])
B = np.array([[0.0], [1.5]])
C = np.array([[1.0, 0.5]])


def _driven_linear():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    return SymbolicSystem(x, f, ca.mtimes(ca.DM(C), x), u=u, input_domain=([-1.0], [1.0]),
                          domain=([-5.0, -5.0], [5.0, 5.0]), name="driven_linear")


def _rk4_matrices(dt):
    """RK4 on ẋ = Ax + Bu with u held: x⁺ = Φx + Γu, Φ = Σ_{k≤4} (dtA)^k/k!,
    Γ = dt Σ_{k≤3} (dtA)^k/(k+1)! B."""
    Phi = sum(np.linalg.matrix_power(dt * A, k) / math.factorial(k) for k in range(5))
    Gam = dt * sum(np.linalg.matrix_power(dt * A, k) / math.factorial(k + 1)
                   for k in range(4)) @ B
    return Phi, Gam


def test_multisine_stays_in_the_box_and_follows_the_seed():
    sysm = systems.get_system("quadtank_pumps")
    sig = Multisine(fill=0.8)
    u = sig.sample(sysm, 5, 400, 0.05, seed=3)
    assert u.shape == (5, 400, 2) and u.dtype == torch.float64
    # centre 3 V, half-width 0.8 V: |u − 3| ≤ 0.8, and reached up to rounding of the sum
    assert float((u - 3.0).abs().max()) <= 0.8 + 1e-12
    torch.testing.assert_close(u, sig.sample(sysm, 5, 400, 0.05, seed=3), rtol=0, atol=0)
    assert not torch.equal(u, sig.sample(sysm, 5, 400, 0.05, seed=4))
    assert not torch.equal(u[0], u[1])              # phases per trajectory
    # the closed form: u = c + r Σ a_k sin(2π f_k t + φ_k) / Σ a_k, phases φ ~ U[0, 2π) drawn
    # (B, nu, F) from the seed's generator
    from kkl_casadi.seeding import generator
    phi = 2 * math.pi * torch.rand((5, 2, 4), generator=generator(3), dtype=torch.float64)
    b, i, k = 3, 1, 117
    t = k * 0.05
    ref = 3.0 + 0.8 * sum(math.sin(2 * math.pi * fk * t + float(phi[b, i, j]))
                          for j, fk in enumerate(sig.freqs)) / 4
    assert float(u[b, k, i]) == pytest.approx(ref, abs=1e-13)
    with pytest.raises(ConfigError, match="no inputs"):
        sig.sample(systems.van_der_pol(), 1, 10, 0.1)
    with pytest.raises(ConfigError, match="fill"):
        Multisine(fill=1.5)


def test_check_input_refuses_bad_signals():
    sysm = _driven_linear()
    ok = torch.zeros(2, 10, 1, dtype=torch.float64)
    assert check_input(sysm, ok, 2, 10) is ok
    with pytest.raises(DataError, match="has 1 known input"):
        check_input(sysm, None, 2, 10)
    with pytest.raises(DataError, match=r"shape \(2, 10, nu=1\)"):
        check_input(sysm, torch.zeros(2, 9, 1, dtype=torch.float64), 2, 10)
    bad = ok.clone()
    bad[1, 4, 0] = math.nan
    with pytest.raises(DataError, match="NaN"):
        check_input(sysm, bad, 2, 10)
    bad = ok.clone()
    bad[0, 7, 0] = 1.5
    with pytest.raises(DataError, match="first at step 7"):
        check_input(sysm, bad, 2, 10)
    with pytest.raises(DataError, match="has no inputs"):
        check_input(systems.van_der_pol(), ok, 2, 10)


def test_driven_plant_is_the_rk4_recursion_of_the_linear_plant():
    sysm, dt = _driven_linear(), 0.05
    x0 = torch.tensor([[1.0, -0.5], [0.2, 0.3]], dtype=torch.float64)
    u = Multisine().sample(sysm, 2, 61, dt, seed=1)
    run = simulate_plant(sysm, x0, "N", dt=dt, n_steps=60, u=u, substeps=1)
    Phi, Gam = _rk4_matrices(dt)
    for b in range(2):
        x = x0[b].numpy()
        for k in range(60):
            np.testing.assert_allclose(run.y[b, k].numpy(), C @ x, rtol=0, atol=1e-13)
            x = Phi @ x + Gam @ u[b, k].numpy()
            np.testing.assert_allclose(run.x[b, k + 1].numpy(), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.y[:, 60].numpy(), run.x[:, 60].numpy() @ C.T, atol=1e-13)
    assert run.u is u or torch.equal(run.u, u)
    # in s substeps the plant is the RK4 recursion of the step dt / s, u_k held over dt
    fine = simulate_plant(sysm, x0, "N", dt=dt, n_steps=60, u=u, substeps=4)
    Phi4, Gam4 = _rk4_matrices(dt / 4)
    x = x0[0].numpy()
    for k in range(60):
        for _ in range(4):
            x = Phi4 @ x + Gam4 @ u[0, k].numpy()
    np.testing.assert_allclose(fine.x[0, -1].numpy(), x, rtol=0, atol=1e-12)
    # a signal one sample short (the 0.1 length) has its last sample held to t_K
    short = simulate_plant(sysm, x0, "N", dt=dt, n_steps=60, u=u[:, :60], substeps=1)
    torch.testing.assert_close(short.x, run.x, rtol=0, atol=0)
    with pytest.raises(DataError, match="known input"):
        simulate_plant(sysm, x0, "N", dt=dt, n_steps=60)


def _kalman_with_input(Q, R, S0, y, u, x0, dt):
    Phi, Gam = _rk4_matrices(dt)
    Qd, Rd = Q * dt, R / dt
    x, P, xs = x0.copy(), S0.copy(), []
    for yk, uk in zip(y, u):
        Sy = C @ P @ C.T + Rd
        G = P @ C.T @ np.linalg.inv(Sy)
        x, P = x + G @ (yk - C @ x), P - G @ Sy @ G.T
        xs.append(x)                                     # x̂_{k|k}
        x, P = Phi @ x + Gam @ uk, Phi @ P @ Phi.T + Qd
    return np.array(xs)


def test_ukf_and_mhe_with_input_are_the_kalman_filter():
    sysm, dt = _driven_linear(), 0.05
    Q, R, S0 = np.diag([0.3, 0.7]), np.array([[0.2]]), np.diag([1.0, 2.0])
    g = torch.Generator().manual_seed(0)
    y = torch.randn(2, 30, 1, generator=g, dtype=torch.float64)
    x0 = torch.randn(2, 2, generator=g, dtype=torch.float64)
    u = Multisine().sample(sysm, 2, 30, dt, seed=2)
    xu = UKF(sysm, Q, R, S0=S0).simulate(y, x0, dt, u=u)
    xe = EKF(sysm, Q, R, S0=S0).simulate(y, x0, dt, u=u)
    xm = MHE(sysm, Q, R, S0=S0, horizon=4, ipopt={"tol": 1e-12}).simulate(y, x0, dt, u=u)
    for b in range(2):
        ref = _kalman_with_input(Q, R, S0, y[b].numpy(), u[b].numpy(), x0[b].numpy(), dt)
        np.testing.assert_allclose(xu[b].numpy(), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(xe[b].numpy(), ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(xm[b].numpy(), ref, rtol=0, atol=1e-9)


def test_open_loop_and_ekf_follow_the_input():
    sysm, dt = _driven_linear(), 0.01
    x0 = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    u = Multisine(freqs=(0.3, 0.7)).sample(sysm, 1, 1001, dt, seed=5)
    run = simulate_plant(sysm, x0, "N", dt=dt, n_steps=1000, u=u, substeps=1)
    # the open loop from the true state is the plant itself
    xo = OpenLoop(sysm).simulate(run.y, x0, dt, u=u)
    torch.testing.assert_close(xo, run.x, rtol=0, atol=1e-12)
    # either EKF from a wrong guess converges onto the driven state; told u = 0 instead, it
    # does not
    for ekf in (EKF(sysm, 1.0, 0.1), EKFContinuous(sysm, 1.0, 0.1)):
        err = {}
        for label, uu in (("u", u), ("zero", torch.zeros_like(u))):
            xe = ekf.simulate(run.y, torch.zeros_like(x0), dt, u=uu)
            err[label] = float((xe[0, -300:] - run.x[0, -300:]).norm(dim=-1).max())
        assert err["u"] < 1e-3 and err["zero"] > 100 * err["u"], (ekf.name, err)
    with pytest.raises(DataError, match="known input"):
        EKF(sysm).simulate(run.y, x0, dt)


def test_evaluation_drives_plant_and_observers_with_one_multisine():
    sysm = systems.get_system("forced_vdp")
    obs = {"ekf": EKF(sysm), "open_loop": OpenLoop(sysm)}
    ev = evaluate_observers(sysm, obs, test="N", n_traj=4, horizon=20.0, t_window=(10.0, 20.0),
                            progress=False)
    assert ev.block["protocol"]["input"]["kind"] == "multisine"
    assert ev.runs["N"].plant.u.shape == (4, 2001, 1)
    assert ev.block["N"]["ekf"]["rmse"] < 0.05 < ev.block["N"]["open_loop"]["rmse"]
    with pytest.raises(ConfigError, match="no inputs"):
        evaluate_observers(systems.van_der_pol(), {"ekf": EKF(systems.van_der_pol())},
                           n_traj=2, u=Multisine(), progress=False)


def test_signals_from_their_command_line_form_and_back():
    from kkl_casadi.evaluation.inputs import Constant, parse_input, signal_from_dict
    assert parse_input("multisine") == Multisine()
    ms = parse_input("multisine:0.1,0.3@0.5")
    assert ms.freqs == (0.1, 0.3) and ms.fill == 0.5
    assert parse_input("constant:0.25") == Constant((0.25,))
    for sig in (Multisine(), ms, Constant((1.0, -2.0))):
        assert signal_from_dict(sig.to_dict()) == sig
    for bad in ("square:1", "constant:", "constant:a", "multisine:0.1,x", "multisine:-1"):
        with pytest.raises(ConfigError) as exc:
            parse_input(bad)
        assert len(str(exc.value).splitlines()) == 1
    from kkl_casadi.evaluation.report import _input_line
    assert "constant input u = (0.25)" in _input_line(Constant((0.25,)).to_dict())
    assert "f = 0.1, 0.3 Hz" in _input_line(dict(ms.to_dict(), seed=0))
    sysm = systems.get_system("forced_vdp")
    u = Constant((0.25,)).sample(sysm, 3, 7, 0.01)
    assert u.shape == (3, 7, 1) and bool((u == 0.25).all())
    with pytest.raises(ConfigError, match="1 input"):
        Constant((0.1, 0.2)).sample(sysm, 1, 2, 0.01)


def test_a_system_carries_its_default_test_signal():
    from kkl_casadi.evaluation.inputs import Constant
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)
    sysm = SymbolicSystem(x, f, ca.mtimes(ca.DM(C), x), u=u, input_domain=([-1.0], [1.0]),
                          domain=([-5.0, -5.0], [5.0, 5.0]), test_input=Constant((0.5,)))
    ev = evaluate_observers(sysm, {"ekf": EKF(sysm)}, test="N", n_traj=2, horizon=2.0,
                            t_window=(1.0, 2.0), progress=False)
    assert ev.block["protocol"]["input"]["kind"] == "constant"
    assert bool((ev.runs["N"].plant.u == 0.5).all())
    with pytest.raises(SystemDefinitionError, match="u="):
        SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0], domain=([-1, -1], [1, 1]),
                       test_input=Constant((0.5,)))


def test_cli_input_signal_is_checked_before_any_file(tmp_path, capsys):
    from kkl_casadi.job import cli
    for argv, msg in ((["vdp", "--input", "constant:0"], "has no inputs"),
                      (["forced_vdp", "--input", "ramp:1"], "unknown input signal"),
                      (["forced_vdp", "--input", "constant:5"], "leaves input_domain"),
                      (["forced_vdp", "--input", "constant:0", "--seeds", "0", "1"],
                       "one run")):
        out = tmp_path / "r"
        assert cli.main(["run", *argv, "--preset", "smoke", "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_the_pipeline_runs_a_system_with_inputs(tmp_path, monkeypatch):
    """`run` on a forced plant: every observer is driven by the given signal, run.json and
    the report say which, and the stage-1 network takes the joint point (x, u)."""
    from kkl_casadi.job import pipeline
    monkeypatch.setattr(pipeline, "TESTS", ("M",))   # the wiring, not the protocol: one test
    out = tmp_path / "f"
    m = pipeline.run("forced_vdp", preset="smoke", out=out, progress=False,
                     compare_R=False, test_input="multisine:0.1,0.2")
    proto = m["evaluation"]["protocol"]
    assert proto["input"]["kind"] == "multisine" and proto["input"]["freqs"] == [0.1, 0.2]
    assert {"kkl_opt_latent", "pgain", "ekf"} <= set(m["evaluation"]["M"])
    # the regression KKL is for autonomous plants: not fitted, and said so
    assert "kkl_regress" not in m["evaluation"]["M"]
    assert "known inputs" in m["stage2"]["not_trained"]["kkl_regress"]
    assert len(m["stage1"]["equilibrium"]) == 3   # (x_e, u_c)
    report = (out / "report.md").read_text()
    assert "Known input" in report and "f = 0.1, 0.2 Hz" in report
    # recorded for `evaluate`, which re-draws the same signal from it
    rec = json.loads((out / "run.json").read_text())["input"]
    assert signal_from_dict(rec) == Multisine(freqs=(0.1, 0.2))
