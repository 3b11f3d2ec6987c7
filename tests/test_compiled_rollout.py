"""Compiled rollouts of the evaluation (kkl_casadi.torch_to_casadi.rollout) against the torch
observers they replace: the same estimates, the fallbacks, the refusals."""

import copy

import numpy as np
import pytest
import torch

from kkl_casadi.errors import DataError
from kkl_casadi.evaluation import plant as plant_mod
from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, PGain
from kkl_casadi.evaluation.inputs import Multisine
from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
from kkl_casadi.kkl.model import KKLObserver, build_model
from kkl_casadi.options.stage2 import resolve_stage2_options
from kkl_casadi.riccati import ConstantInfoInv
from kkl_casadi.systems import get_system, van_der_pol
from kkl_casadi.torch_to_casadi import DeployError
from kkl_casadi.torch_to_casadi import rollout as rollout_mod
from kkl_casadi.torch_to_casadi.rollout import CompiledObserver, compile_observers, compiled

from helpers import NoJit


def _kkl(system, latent="noderen", dtype="float64", seed=0):
    """An untrained KKL observer of the quick architecture (random weights: the rollout, not
    the training, is under test); its latent dynamics made fast enough to move in 2 s."""
    cfg = resolve_stage2_options("quick", {"dtype": dtype})
    model = build_model(system.nx, system.ny, system.domain, cfg, latent,
                        torch.Generator().manual_seed(seed),
                        input_domain=getattr(system, "input_domain", None) if system.nu
                        else None)
    return KKLObserver(model, f"kkl_{latent}", system=system)


def _data(system, B=4, horizon=2.0, dt=0.01, seed=1, u=None):
    x0, xh0 = draw_initial_states(system, B, seed)
    pl = simulate_plant(system, x0, "M", dt=dt, horizon=horizon, seed=seed, u=u)
    return pl.y, xh0


def _rel(a, b):
    a, b = torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)
    return float((a - b).abs().max() / b.abs().max())


@pytest.fixture(scope="module")
def vdp():
    return van_der_pol()


@pytest.mark.parametrize("latent", ["noderen", "linear"])
def test_compiled_kkl_observer_equals_the_torch_rollout(vdp, latent, monkeypatch):
    # several chunks of the accumulated step, the last one shorter
    monkeypatch.setattr(plant_mod, "CHUNK", 64)
    obs = _kkl(vdp, latent)
    y, xh0 = _data(vdp)
    fast = compiled(obs)
    assert isinstance(fast, CompiledObserver) and fast.name == obs.name
    with torch.no_grad():
        ref = obs.simulate(y, xh0, 0.01)
        z0 = obs.model.T(xh0)
        zref = obs.simulate_latent(y, z0, 0.01)
    out = fast.simulate(y, xh0, 0.01)
    assert out.shape == ref.shape and out.dtype == y.dtype
    assert _rel(out, ref) < 1e-12
    assert _rel(fast.simulate_latent(y, z0, 0.01), zref) < 1e-12
    # NumPy arguments, as every observer takes them
    assert _rel(fast.simulate(y.numpy(), xh0.numpy(), 0.01), ref) < 1e-12


def test_a_float32_model_has_its_latent_state_integrated_in_float64(vdp):
    obs = _kkl(vdp, dtype="float32")
    y, xh0 = _data(vdp)
    fast = compiled(obs)
    with torch.no_grad():
        ref32 = obs.simulate(y, xh0, 0.01)            # torch, in float32
        z0 = obs.model.T(xh0.float())
        # the float64 copy of the same weights: the latent trajectory the compiled step takes
        copy64 = KKLObserver(copy.deepcopy(obs.model).double(), obs.name, system=vdp)
        z64 = copy64.simulate_latent(y, z0.double(), 0.01)
    out = fast.simulate(y, xh0, 0.01)
    assert out.dtype == torch.float64 and _rel(out, ref32) < 1e-5    # float32 rounding
    z = fast.simulate_latent(y, z0, 0.01)
    assert z.dtype == torch.float32                   # the model's dtype, as the torch observer
    assert _rel(fast.latent(y.numpy(), None, z0.double().numpy(),
                            np.full(y.shape[1], 0.01)), z64) < 1e-12
    assert _rel(z, z64) < 1e-6


def test_compiled_filters_equal_the_torch_filters(vdp, monkeypatch):
    monkeypatch.setattr(plant_mod, "CHUNK", 50)
    y, xh0 = _data(vdp, B=3, horizon=1.5)
    Q, R, S0 = np.diag([0.5, 2.0]), np.array([[0.3]]), np.array([[2.0, 0.3], [0.3, 1.0]])
    for cls in (EKF, EKFContinuous, UKF):
        obs = cls(vdp, Q, R, S0=S0)
        ref = obs.simulate(y, xh0, 0.01)
        out = compiled(obs).simulate(y, xh0, 0.01)
        assert _rel(out, ref) < 1e-12, cls.__name__


def test_irregular_steps_and_known_inputs(monkeypatch):
    """A system with a known input and a recording's own step lengths: every compiled
    observer follows its torch form (u_k held, the step's own dt)."""
    monkeypatch.setattr(plant_mod, "CHUNK", 16)
    s = get_system("forced_vdp")
    B, N = 3, 60
    u = Multisine().sample(s, B, N, 0.01, seed=2)
    y, xh0 = _data(s, B=B, horizon=(N - 1) * 0.01, u=u)
    steps = (0.01 + 0.004 * np.sin(np.arange(N - 1))).tolist()
    for obs in (_kkl(s), EKF(s, 1.0, 0.5), EKFContinuous(s, 1.0, 0.5),
                UKF(s, 1.0, 0.5, alpha=0.8, kappa=1.0)):
        with torch.no_grad():
            ref = obs.simulate(y, xh0, steps, u=u)
        out = compiled(obs).simulate(y, xh0, steps, u=u)
        assert _rel(out, ref) < 1e-12, obs.name
    kkl = _kkl(s)
    with torch.no_grad():
        z0 = kkl.model.T(xh0)
        zref = kkl.simulate_latent(y, z0, steps, u=u)
    assert _rel(compiled(kkl).simulate_latent(y, z0, steps, u=u), zref) < 1e-12
    with pytest.raises(DataError, match="u"):      # the torch observer's own check
        compiled(kkl).simulate(y, xh0, 0.01)
    # no trajectory: an empty result of the right shape
    assert compiled(kkl).simulate(y[:0], xh0[:0], 0.01, u=u[:0]).shape == (0, N, s.nx)


def test_what_is_not_compiled_runs_in_torch(vdp, monkeypatch):
    kkl = _kkl(vdp)
    observers = {"kkl": kkl, "ekf": EKF(vdp), "ukf": UKF(vdp),
                 "pgain": PGain(vdp, ConstantInfoInv(np.eye(2)))}
    out, engine = compile_observers(observers)
    assert list(out) == list(observers)
    assert engine == {"kkl": "casadi", "ekf": "casadi", "ukf": "casadi", "pgain": "torch"}
    assert out["pgain"] is observers["pgain"]
    # another device: nothing compiled
    _, engine = compile_observers(observers, device="cuda")
    assert set(engine.values()) == {"torch"}
    # a gradient: the torch observer takes the call
    y, xh0 = _data(vdp, B=2, horizon=0.2)
    g = out["kkl"].simulate(y, xh0, 0.01, grad=True)
    assert g.requires_grad
    ekf = EKF(vdp)
    ekf.requires_grad = True              # a filter differentiated through its simulate
    assert compiled(ekf).simulate(y, xh0.clone().requires_grad_(), 0.01).requires_grad
    with pytest.raises(DeployError, match="no compiled rollout for a PGain"):
        compiled(observers["pgain"])
    with pytest.raises(DeployError, match="needs the SymbolicSystem"):
        compiled(EKF(vdp.to_torch()))
    with pytest.raises(DeployError, match="no latent state"):
        out["ekf"].simulate_latent(y, xh0, 0.01)


def test_without_a_compiler_every_observer_keeps_its_torch_rollout(vdp, monkeypatch):
    monkeypatch.setattr(rollout_mod, "_STEPS", {})
    monkeypatch.setattr(plant_mod, "ca", NoJit())
    observers = {"kkl": _kkl(vdp), "ekf": EKF(vdp)}
    assert compiled(observers["ekf"]) is None
    out, engine = compile_observers(observers)
    assert engine == {"kkl": "torch", "ekf": "torch"}
    assert out["kkl"] is observers["kkl"]


def test_the_ukf_trajectories_whose_factor_fails_are_the_torch_filters(vdp, monkeypatch):
    """Where the compiled UKF's estimates are not finite (its Cholesky factor failed, where the
    torch filter takes an eigenvalue-clamped one), the torch UKF runs those trajectories."""
    y, xh0 = _data(vdp, B=4, horizon=0.5)
    ukf = UKF(vdp)
    ref = ukf.simulate(y, xh0, 0.01)
    fast = compiled(ukf)
    real = CompiledObserver._estimates

    def broken(self, *args):             # a factor that failed on trajectory 2 at step 10
        xh = real(self, *args)
        xh[2, 10:] = float("nan")
        return xh

    monkeypatch.setattr(CompiledObserver, "_estimates", broken)
    calls = []
    monkeypatch.setattr(ukf, "simulate", lambda y_, x_, dt, **kw: calls.append(y_.shape[0])
                        or UKF.simulate(ukf, y_, x_, dt, **kw))
    out = fast.simulate(y, xh0, 0.01)
    assert calls == [1]                  # only the broken trajectory ran again
    assert _rel(out, ref) < 1e-12
