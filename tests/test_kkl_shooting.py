"""The stage-2 trajectory-consistency loss (kkl_casadi.kkl.shooting) and its training phase.

ℓ_traj is checked against the latent ODE integrated by scipy's ``solve_ivp`` (y linear between
samples, a known input held), its gradient through the rollout against a central finite
difference, and the phase against what it is for: it lowers ℓ_traj on validation windows,
an interrupted phase resumes to the weights of an uninterrupted one, and a bad option is a
clear error before any training.
"""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.kkl import build_model, train_observer
from kkl_casadi.kkl import run as run_mod
from kkl_casadi.kkl.shooting import shooting_data, shooting_losses, shooting_windows
from kkl_casadi.options import STAGE2_PRESETS as PRESETS
from kkl_casadi.options import resolve_stage2_options
from kkl_casadi.riccati import ConstantInfoInv
from kkl_casadi.seeding import generator
from kkl_casadi.systems import get_system

CFG = dict(PRESETS["smoke"], shoot_traj=6, traj_horizon=2.0, shoot_window=0.3)


def _model(system):
    cfg = dict(CFG, dtype="float64")
    box = system.input_domain if system.nu else None
    return build_model(system.nx, system.ny, system.domain, cfg, "noderen", generator(3),
                       input_domain=box)


@pytest.mark.parametrize("name", ["vdp", "forced_vdp"])
def test_trajectory_loss_is_the_latent_ode_along_the_windows(name):
    system = get_system(name)
    model = _model(system)
    data = shooting_data(system, CFG, seed=3)
    assert data.x.shape[0] >= 4 and data.steps == round(0.3 / data.dt)
    traj, start = shooting_windows(data, 5, generator(9))
    with torch.no_grad():
        got = shooting_losses(model, data, traj, start)

    def np_fn(mod, a):
        with torch.no_grad():
            return mod(torch.as_tensor(a, dtype=torch.float64)[None])[0].numpy()

    mats = model.phi.matrices()
    sq_x, sq_z = [], []
    for b, s in zip(traj.tolist(), start.tolist()):
        ks = np.arange(s, s + data.steps + 1)
        x, y = data.x[b, ks].numpy(), data.y[b, ks].numpy()
        u = None if data.u is None else data.u[b, ks].numpy()
        ts = data.dt * np.arange(ks.size)

        def rhs(t, z):
            k = min(int(t / data.dt), ks.size - 2)
            a = (t - ts[k]) / data.dt
            yt = (1 - a) * y[k] + a * y[k + 1]
            yt = torch.as_tensor(yt)[None]
            ut = None if u is None else torch.as_tensor(u[k])[None]
            with torch.no_grad():
                v = model.latent_input(yt, ut)
                return model.phi.apply(mats, torch.as_tensor(z)[None], v)[0].numpy()

        sol = solve_ivp(rhs, (0.0, ts[-1]), np_fn(model.T, x[0]), t_eval=ts, rtol=1e-11,
                        atol=1e-12, max_step=data.dt / 4)
        z = sol.y.T[1:]
        sq_x += [np.sum((np_fn(model.tau, zj) - xj) ** 2) for zj, xj in zip(z, x[1:])]
        sq_z += [np.sum((zj - np_fn(model.T, xj)) ** 2) for zj, xj in zip(z, x[1:])]
    assert float(got["l_traj"]) == pytest.approx(np.mean(sq_x), rel=1e-6)
    assert float(got["l_traj_latent"]) == pytest.approx(np.mean(sq_z), rel=1e-6)
    assert float(got["l_traj"]) > 1e-4     # an untrained model: not a trivial zero


def test_trajectory_loss_gradient_matches_a_finite_difference():
    system = get_system("vdp")
    model = _model(system)
    data = shooting_data(system, CFG, seed=3)
    traj, start = shooting_windows(data, 4, generator(1))
    params = [p for p in model.parameters() if p.requires_grad]
    gen = generator(5)
    dirs = [torch.randn(p.shape, generator=gen, dtype=p.dtype) for p in params]

    def value():
        ls = shooting_losses(model, data, traj, start)
        return ls["l_traj"] + 0.7 * ls["l_traj_latent"]

    loss = value()
    grads = torch.autograd.grad(loss, params)
    analytic = sum(float((g * d).sum()) for g, d in zip(grads, dirs))
    h = 1e-5
    vals = []
    with torch.no_grad():
        for sgn in (1, -1):
            for p, d in zip(params, dirs):
                p.add_(sgn * h * d)
            vals.append(float(value()))
            for p, d in zip(params, dirs):
                p.sub_(sgn * h * d)
    numeric = (vals[0] - vals[1]) / (2 * h)
    assert analytic == pytest.approx(numeric, rel=1e-5)
    assert abs(analytic) > 1e-6


OPTS = {"iters": 20, "lm_steps": 2, "lm_points": 16, "lm_chunk": 1, "val_every": 10,
        "ckpt_every": 2, "shoot_iters": 6, "shoot_traj": 8, "traj_horizon": 3.0,
        "shoot_window": 0.5, "shoot_batch": 8, "shoot_lr": 3e-3}


def test_shooting_phase_lowers_the_validation_trajectory_loss():
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    opts = dict(OPTS, shoot_iters=60, val_every=60)
    obs, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            seed=1, progress=False, options=opts)
    base, m0 = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                              seed=1, progress=False, options=dict(opts, shoot_iters=0))
    assert m["shoot_iters"] == 60 and "l_traj" not in m0
    # the phase's own record: validation windows before it and after it
    from kkl_casadi.kkl.run import TrainingRun, validation_traj_loss
    cfg = resolve_stage2_options("smoke", opts)
    run = TrainingRun(plant, info, np.eye(2), np.eye(1), "kkl_contract", "smoke", 1, cfg, None,
                      "cpu")
    run.model.load_state_dict(base.model.state_dict())
    before = validation_traj_loss(run)["l_traj"]
    assert m["l_traj"] < 0.8 * before


def test_a_phase_that_does_not_improve_keeps_the_polished_weights():
    """Kept are the weights of lowest validation ℓ_traj among the phase's checkpoints: with a
    learning rate far too large the phase only makes things worse, and the polished weights
    come back unchanged."""
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    opts = dict(OPTS, shoot_iters=4, shoot_lr=0.1, val_every=2)
    obs, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            seed=1, progress=False, options=opts)
    base, _ = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                             seed=1, progress=False, options=dict(opts, shoot_iters=0))
    assert m["shoot_kept"] == 0
    for a, b in zip(base.model.state_dict().values(), obs.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("opts", [OPTS, dict(OPTS, shoot_lr=0.1, val_every=2)],
                         ids=["kept at the end", "kept at the start"])
def test_an_interrupted_shooting_phase_resumes_exactly(tmp_path, monkeypatch, opts):
    """Also where the weights kept are the phase's start (its best, carried in the
    checkpoint across the interruption)."""
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    ref, m_ref = train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent",
                                preset="smoke", seed=4, progress=False, options=opts)
    real = run_mod._shooting_loss

    def interrupted(run, k, l_opt):
        if k == 3:
            raise KeyboardInterrupt
        return real(run, k, l_opt)

    out = tmp_path / "s2"
    monkeypatch.setattr(run_mod, "_shooting_loss", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke", seed=4,
                       out=out, progress=False, options=opts)
    monkeypatch.setattr(run_mod, "_shooting_loss", real)
    res, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                            seed=4, out=out, progress=False, options=opts)
    assert m["shoot_iters"] == 6 and math.isfinite(m["l_traj"])
    assert m["shoot_kept"] == m_ref["shoot_kept"]
    if opts["shoot_lr"] == 0.1:
        assert m["shoot_kept"] == 0
    for a, b in zip(ref.model.state_dict().values(), res.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_bad_shooting_options_are_refused_before_training():
    with pytest.raises(ConfigError, match="shoot_iters must be an integer >= 0"):
        resolve_stage2_options("smoke", {"shoot_iters": -1})
    with pytest.raises(ConfigError, match="shoot_window must be a positive number"):
        resolve_stage2_options("smoke", {"shoot_window": 0})
    with pytest.raises(ConfigError, match="w_traj must be a non-negative number"):
        resolve_stage2_options("smoke", {"w_traj": -1.0})
    with pytest.raises(ConfigError, match="no trajectory term"):
        resolve_stage2_options("smoke", {"shoot_iters": 2, "w_traj": 0, "w_traj_latent": 0})
    plant = get_system("vdp")
    with pytest.raises(ConfigError, match="shoot_window .* must be shorter than traj_horizon"):
        train_observer(plant, ConstantInfoInv(np.eye(2)), 1.0, 1.0, variant="kkl_contract",
                       preset="smoke", progress=False,
                       options={"shoot_iters": 2, "shoot_window": 40.0})
    with pytest.raises(DataError, match="shorter than the plant's sample period"):
        shooting_data(plant, dict(CFG, shoot_window=0.001), seed=0)


def test_streams_of_their_own_and_windows_inside_the_trajectories():
    """At seed 0 too the validation trajectories are not the training ones, and the windows
    cover every start that fits, from the first sample to the last window's."""
    plant = get_system("vdp")
    train = shooting_data(plant, CFG, seed=0)
    val = shooting_data(plant, CFG, seed=0, validation=True)
    assert not torch.equal(train.x[:, 0], val.x[:, 0])
    again = shooting_data(plant, CFG, seed=0)
    assert torch.equal(train.x, again.x)
    traj, start = shooting_windows(train, 20000, generator(0))
    K1 = train.x.shape[1]
    assert int(start.min()) == 0 and int(start.max()) == K1 - train.steps - 1
    assert int(traj.min()) == 0 and int(traj.max()) == train.x.shape[0] - 1


def test_a_finished_training_continues_into_a_new_shooting_phase(tmp_path):
    """A checkpoint trained without the phase, rerun with its options, goes on into it and ends
    with the weights of a training that had them from the start; another option changed is
    still refused."""
    from kkl_casadi.errors import CheckpointError
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    ref, _ = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            seed=4, progress=False, options=OPTS)
    out = tmp_path / "s2"
    train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke", seed=4,
                   out=out, progress=False, options=dict(OPTS, shoot_iters=0))
    res, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            seed=4, out=out, progress=False, options=OPTS)
    assert m["shoot_iters"] == OPTS["shoot_iters"] and "shoot_kept" in m
    for a, b in zip(ref.model.state_dict().values(), res.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(CheckpointError, match="other stage-2 options \\(shoot_iters\\)"):
        train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke", seed=4,
                       out=out, progress=False, options=dict(OPTS, shoot_iters=9))


def test_restarts_each_end_with_the_shooting_phase():
    from kkl_casadi.kkl import restart_seed
    plant = get_system("vdp")
    info = ConstantInfoInv(np.eye(2))
    opts = dict(OPTS, restarts=2, restart_select="loss")
    res, m = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                            seed=4, progress=False, options=opts)
    r = m["restart"]["chosen"]
    one, m1 = train_observer(plant, info, 1.0, 1.0, variant="kkl_contract", preset="smoke",
                             seed=restart_seed(4, r), progress=False, options=OPTS)
    assert m["shoot_kept"] == m1["shoot_kept"]
    for a, b in zip(one.model.state_dict().values(), res.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
