"""kkl_casadi.torch_to_casadi: torch → CasADi SX → C, exact against the trained torch models.

References: the torch models themselves (``KKLObserver.simulate`` / ``simulate_latent``, the
modules' ``forward``), ``torch.func.jacrev`` for first derivatives, the torch EKF, and a C
compiler for the generated code.  Every observer is trained (smoke preset, float64) so the
skip paths, biases and injections are away from their initial values.
"""

import copy
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch
from torch import nn
from torch.func import jacrev, vmap

from kkl_casadi import to_casadi
from kkl_casadi.job import export_run
from kkl_casadi.torch_to_casadi import (CompilerNotFoundError, DeployError, ekf_step_function,
                                        find_c_compiler)
from kkl_casadi.errors import CheckpointError, KKLError
from kkl_casadi.evaluation import EKF
from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
from kkl_casadi.integrate import rk4_step
from kkl_casadi.kkl import KKLObserver, NodeREN, load_observer, train_observer
from kkl_casadi.riccati import ConstantInfoInv, train_info_inv
from kkl_casadi.storage import atomic_write_json
from kkl_casadi.systems import get_system

ROOT = Path(__file__).resolve().parents[1]
DT = 0.01
#: key -> (variant, config overrides); "opt_tanh": y through the nonlinearity (D12 free)
CASES = {"opt": ("kkl_opt", {}), "opt_tanh": ("kkl_opt", {"affine_injection": False}),
         "opt_latent": ("kkl_opt_latent", {}), "contract": ("kkl_contract", {}),
         "heuristic": ("kkl_heuristic", {})}
VALUE_TOL, JAC_TOL, TRAJ_TOL = 1e-12, 1e-10, 1e-10


def _write_run(run_dir: Path, system) -> None:
    atomic_write_json(run_dir / "run.json", {
        "system": "vdp", "system_name": system.name, "fingerprint": system.fingerprint,
        "preset": "smoke", "seed": 0, "Q": np.eye(2), "R": np.eye(1), "compare_R": False})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A run folder (run.json, stage1/, stage2/) with every variant, and a second one with the
    tanh-injection kkl_opt; all trained with the smoke preset in float64."""
    system = get_system("vdp")
    base = tmp_path_factory.mktemp("deploy")
    runs = {"main": base / "run", "tanh": base / "run_tanh"}
    info, _ = train_info_inv(system, preset="smoke", out=runs["main"] / "stage1", progress=False)
    observers = {}
    for key, (variant, extra) in CASES.items():
        run = runs["tanh"] if key == "opt_tanh" else runs["main"]
        observers[key], _ = train_observer(
            system, info, 1.0, 1.0, variant=variant, preset="smoke", progress=False,
            out=run / "stage2", options={"dtype": "float64", **extra})
    for run in runs.values():
        _write_run(run, system)
    (runs["tanh"] / "stage1").mkdir()
    return {"system": system, "info": info, "observers": observers, "runs": runs}


def _rel(a, b) -> float:
    """Max abs difference relative to the largest entry of the reference."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _points(system, obs, n=200, seed=0):
    """x in the domain box enlarged by 1.5, z around T̂(x) and beyond, y in [-5, 5]."""
    rng = np.random.default_rng(seed)
    lo, hi = system.domain
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = c + 1.5 * r * rng.uniform(-1, 1, (n, system.nx))
    with torch.no_grad():
        zt = obs.model.T(torch.as_tensor(x)).numpy()
    z = zt + rng.normal(size=zt.shape) * (0.3 * zt.std(0) + 0.1)
    y = rng.uniform(-5, 5, (n, system.ny))
    return x, z, y


def _cmap(f, *cols):
    """Evaluate a CasADi function on many points (columns), return rows."""
    n = cols[0].shape[0]
    out = f.map(n)(*[np.asarray(c, float).T for c in cols])
    outs = out if isinstance(out, (tuple, list)) else [out]
    return [np.asarray(o).T for o in outs]


def test_observers_are_trained(trained):
    """The weights moved away from their initial values (zero skip paths and biases)."""
    for key, obs in trained["observers"].items():
        assert obs.model.T.skip.weight.abs().max() > 1e-4, key
        assert obs.model.tau.skip.weight.abs().max() > 1e-4, key
        if isinstance(obs.model.phi, NodeREN):
            assert obs.model.phi.bx.abs().max() > 1e-4, key
            assert obs.model.phi.bv.abs().max() > 1e-4, key
    assert trained["observers"]["opt_tanh"].model.phi.D12 is not None
    assert trained["observers"]["opt"].model.phi.D12 is None


@pytest.mark.parametrize("key", list(CASES))
def test_values_match_torch(trained, key):
    system, obs = trained["system"], trained["observers"][key]
    F = to_casadi(obs)
    assert set(F) == {"phi", "tau", "T", "step"}
    for f in F.values():
        assert f.class_name() == "SXFunction" and not f.has_free()
    x, z, y = _points(system, obs)
    X, Z, Y = (torch.as_tensor(a) for a in (x, z, y))
    with torch.no_grad():
        ref = {"T": obs.model.T(X).numpy(), "tau": obs.model.tau(Z).numpy(),
               "phi": obs.model.phi(Z, Y).numpy()}
        for h in (DT, 0.1):
            ref[f"step{h}"] = obs.simulate_latent(Y[:, None, :], Z, h)[:, 1].numpy()
    got = {"T": _cmap(F["T"], x)[0], "tau": _cmap(F["tau"], z)[0],
           "phi": _cmap(F["phi"], z, y)[0]}
    for h in (DT, 0.1):
        got[f"step{h}"] = _cmap(F["step"], z, y, np.full((len(z), 1), h))[0]
    errs = {k: _rel(got[k], ref[k]) for k in ref}
    print(f"\n[values] {key}: " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert max(errs.values()) < VALUE_TOL, errs


@pytest.mark.parametrize("key", list(CASES))
def test_jacobians_match_autograd(trained, key):
    system, obs = trained["system"], trained["observers"][key]
    F = to_casadi(obs)
    x, z, y = _points(system, obs, n=40, seed=1)
    X, Z, Y = (torch.as_tensor(a) for a in (x, z, y))
    m = obs.model

    def step(zz, yy):
        return rk4_step(lambda a, b: m.phi(a, b), zz, yy, DT)

    ref = {"T/x": vmap(jacrev(m.T))(X), "tau/z": vmap(jacrev(m.tau))(Z)}
    ref["phi/z"], ref["phi/y"] = vmap(jacrev(lambda a, b: m.phi(a, b), argnums=(0, 1)))(Z, Y)
    ref["step/z"], ref["step/y"] = vmap(jacrev(step, argnums=(0, 1)))(Z, Y)
    xs, zs, ys = (ca.SX.sym(n, k) for n, k in (("x", obs.nx), ("z", obs.nz), ("y", obs.ny)))
    e_phi, e_step = F["phi"](zs, ys), F["step"](zs, ys, DT)
    J = {"T/x": ca.Function("j", [xs], [ca.jacobian(F["T"](xs), xs)]),
         "tau/z": ca.Function("j", [zs], [ca.jacobian(F["tau"](zs), zs)]),
         "phi/z": ca.Function("j", [zs, ys], [ca.jacobian(e_phi, zs)]),
         "phi/y": ca.Function("j", [zs, ys], [ca.jacobian(e_phi, ys)]),
         "step/z": ca.Function("j", [zs, ys], [ca.jacobian(e_step, zs)]),
         "step/y": ca.Function("j", [zs, ys], [ca.jacobian(e_step, ys)])}
    args = {"T/x": (x,), "tau/z": (z,)}
    errs = {}
    for k, f in J.items():
        pts = args.get(k, (z, y))
        got = np.stack([np.asarray(f(*(p[i] for p in pts))) for i in range(len(pts[0]))])
        errs[k] = _rel(got, ref[k].detach().numpy())
    print(f"\n[jacobians] {key}: " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert max(errs.values()) < JAC_TOL, errs


@pytest.mark.parametrize("key", list(CASES))
def test_trajectory_matches_simulate(trained, key):
    """3000 Test-M steps of ``step`` (and ``tau``) against simulate / simulate_latent."""
    system, obs = trained["system"], trained["observers"][key]
    F = to_casadi(obs)
    K = 3000
    x0, xhat0 = draw_initial_states(system, 2, seed=5)
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=5)
    with torch.no_grad():
        xs_ref = obs.simulate(plant.y, xhat0, DT).numpy()
        zs_ref = obs.simulate_latent(plant.y, obs.model.T(xhat0), DT).numpy()
    roll = F["step"].mapaccum("roll", K)
    tau = F["tau"].map(K + 1)
    ez, ex = 0.0, 0.0
    for b in range(2):
        z0 = np.asarray(F["T"](xhat0[b].numpy()))
        zs = np.hstack([z0, np.asarray(roll(z0, plant.y[b].numpy().T, np.full((1, K), DT)))])
        xs = np.asarray(tau(zs))
        ez = max(ez, _rel(zs.T, zs_ref[b]))
        ex = max(ex, _rel(xs.T, xs_ref[b]))
    print(f"\n[trajectory] {key}: latent {ez:.2e}, xhat {ex:.2e}")
    assert ez < TRAJ_TOL and ex < TRAJ_TOL, (ez, ex)


def test_info_inv_values_and_jacobian(trained):
    system, info = trained["system"], trained["info"]
    assert info._has_anchor  # the vdp stage 1 pins P̂⁻¹ at the equilibrium
    # a copy whose last bias pushes the diagonal raw outputs past softplus' threshold 20
    big = copy.deepcopy(info)
    with torch.no_grad():
        big.mlp[-1].bias[big._is_diag] += 21.0
    big._has_anchor = False
    rng = np.random.default_rng(2)
    lo, hi = system.domain
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = c + 1.5 * r * rng.uniform(-1, 1, (60, 2))
    X = torch.as_tensor(x)
    for net, label in ((info, "trained"), (big, "softplus past threshold")):
        f = to_casadi(net)
        assert f.size_out(0) == (2, 2) and f.class_name() == "SXFunction"
        with torch.no_grad():
            ref = net(X).numpy()
        got = np.stack([np.asarray(f(p)) for p in x])
        xs = ca.SX.sym("x", 2)
        jf = ca.Function("j", [xs], [ca.jacobian(ca.vec(f(xs)), xs)])
        # CasADi vec is column-major: d vec(P) / dx, rows (i + 2 j)
        jref = vmap(jacrev(net))(X).permute(0, 2, 1, 3).reshape(-1, 4, 2).detach().numpy()
        jgot = np.stack([np.asarray(jf(p)) for p in x])
        ev, ej = _rel(got, ref), _rel(jgot, jref)
        print(f"\n[info_inv] {label}: values {ev:.2e}, jacobian {ej:.2e}")
        assert ev < VALUE_TOL and ej < JAC_TOL, (label, ev, ej)
    with torch.no_grad():
        s = (X - big._centre) / big._half
        assert (big.mlp(s)[:, big._is_diag] + big._SP_SHIFT > 20).any()
    S = np.array([[2.0, 0.3], [0.3, 1.0]])
    fS = to_casadi(ConstantInfoInv(S))
    assert np.array_equal(np.asarray(fS([0.7, -3.0])), S)


def test_float32_model_is_translated_as_its_float64_copy(trained):
    obs = trained["observers"]["opt"]
    obs32 = KKLObserver(copy.deepcopy(obs.model).float(), obs.name, meta=obs.meta)
    obs64 = KKLObserver(copy.deepcopy(obs32.model).double(), obs.name, meta=obs.meta)
    F = to_casadi(obs32)
    x, z, y = _points(trained["system"], obs, n=50, seed=3)
    with torch.no_grad():
        ref = obs64.simulate_latent(torch.as_tensor(y)[:, None, :], torch.as_tensor(z), DT)
        ref32 = obs32.simulate_latent(torch.as_tensor(y)[:, None, :], torch.as_tensor(z), DT)
    got = _cmap(F["step"], z, y, np.full((50, 1), DT))[0]
    assert _rel(got, ref[:, 1].numpy()) < VALUE_TOL
    assert _rel(got, ref32[:, 1].numpy()) > 1e-9  # the float32 rounding is not what we match


def test_unknown_modules_are_refused(trained):
    obs = trained["observers"]["opt"]

    class MyREN(NodeREN):
        pass

    bad = copy.deepcopy(obs)
    bad.model.phi.__class__ = MyREN
    with pytest.raises(DeployError, match="no CasADi translation for a .*MyREN"):
        to_casadi(bad)
    bad = copy.deepcopy(obs)
    bad.model.T.linears[1] = nn.Sequential(nn.Linear(16, 16, dtype=torch.float64), nn.ReLU())
    with pytest.raises(DeployError, match=r"T\.linears\.1\.1: .*ReLU"):
        to_casadi(bad)
    bad = copy.deepcopy(obs)
    bad.model.tau.extra = nn.Linear(2, 2)
    with pytest.raises(DeployError, match="unexpected submodules"):
        to_casadi(bad)
    for thing in (nn.ReLU(), "observer", torch.zeros(3)):
        with pytest.raises(DeployError):
            to_casadi(thing)
    with pytest.raises(DeployError, match="C identifier"):
        to_casadi(obs, name="my observer")
    bad = copy.deepcopy(obs)
    with torch.no_grad():
        bad.model.phi.bx[0] = float("nan")
    with pytest.raises(DeployError, match="NaN"):
        to_casadi(bad)
    assert issubclass(DeployError, KKLError)


def test_export_run_writes_plain_casadi_files(trained, tmp_path):
    system, run = trained["system"], trained["runs"]["main"]
    res = export_run(run, variant="kkl_opt_latent", out=tmp_path / "exp")
    out = Path(res["out"])
    meta = json.loads((out / "observer.json").read_text())
    assert meta["nx"] == 2 and meta["ny"] == 1 and meta["nz"] == 4 and meta["dt"] == DT
    assert meta["fingerprint"] == system.fingerprint and meta["variant"] == "kkl_opt_latent"
    assert meta["Q"] == np.eye(2).tolist() and meta["R"] == [[1.0]]
    for name in ("T", "tau", "phi", "step", "info_inv"):
        assert (out / f"{name}.casadi").is_file()
    assert not list(out.glob(".*"))  # no temporary files left behind
    # load with plain casadi in a fresh interpreter: neither torch nor kkl_casadi imported
    obs = load_observer(run / "stage2" / "observer_kkl_opt_latent.pt", system)
    x0, xhat0 = draw_initial_states(system, 1, seed=7)
    plant = simulate_plant(system, x0, "M", n_steps=200, dt=DT, seed=7)
    code = (
        "import json, sys, casadi as ca\n"
        "d = sys.argv[1]; a = json.loads(sys.stdin.read())\n"
        "T, step, tau, P = (ca.Function.load(d + '/' + n + '.casadi')\n"
        "                   for n in ('T', 'step', 'tau', 'info_inv'))\n"
        "z = T(a['xhat0']); xs = [tau(z).full().ravel().tolist()]\n"
        "for yk in a['y']:\n"
        "    z = step(z, yk, a['dt']); xs.append(tau(z).full().ravel().tolist())\n"
        "bad = [m for m in ('torch', 'kkl_casadi') if m in sys.modules]\n"
        "print(json.dumps({'x': xs, 'P': P(a['xhat0']).full().tolist(), 'bad': bad}))\n")
    payload = json.dumps({"xhat0": xhat0[0].tolist(), "y": plant.y[0].tolist(), "dt": DT})
    env = dict(os.environ, PYTHONPATH="")
    proc = subprocess.run([sys.executable, "-c", code, str(out)], input=payload,
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["bad"] == []
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, DT)[0].numpy()
        Pref = trained["info"](xhat0[:1])[0].numpy()
    assert _rel(got["x"], ref) < TRAJ_TOL
    assert _rel(got["P"], Pref) < VALUE_TOL


@pytest.mark.parametrize("run_key,variant", [("main", "kkl_opt_latent"), ("tanh", "kkl_opt")])
def test_compiled_c_matches_torch(trained, tmp_path, run_key, variant):
    try:
        find_c_compiler()
    except CompilerNotFoundError as exc:
        pytest.skip(f"no C compiler: {exc}")
    system, run = trained["system"], trained["runs"][run_key]
    res = export_run(run, variant=variant, out=tmp_path / "c", c=True)
    binary = Path(res["binary"])
    assert binary.is_file() and (binary.parent / "kkl_observer.h").is_file()
    obs = load_observer(run / "stage2" / f"observer_{variant}.pt", system)
    K = 3000
    x0, xhat0 = draw_initial_states(system, 1, seed=11)
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=11)
    lines = "\n".join(" ".join(f"{v:.17g}" for v in yk) for yk in plant.y[0].tolist())
    proc = subprocess.run([str(binary)] + [f"{v:.17g}" for v in xhat0[0].tolist()],
                          input=lines + "\n", capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    got = np.array([[float(v) for v in ln.split()] for ln in proc.stdout.splitlines()])
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, DT)[0].numpy()
    assert got.shape == ref.shape == (K + 1, 2)
    err = _rel(got, ref)
    print(f"\n[compiled C] {run_key}/{variant}: {K} steps, max rel error {err:.2e}")
    assert err < TRAJ_TOL
    bad = subprocess.run([str(binary)], input="1 2\n", capture_output=True, text=True)
    assert bad.returncode == 1 and "expected 1 number" in bad.stderr


def test_export_bad_inputs(trained, tmp_path, monkeypatch):
    run = trained["runs"]["main"]
    with pytest.raises(DeployError, match="unknown variant 'kkl_best'"):
        export_run(run, variant="kkl_best", out=tmp_path / "a")
    with pytest.raises(CheckpointError, match="no run.json"):
        export_run(tmp_path, out=tmp_path / "b")
    # an info_inv checkpoint where the observer should be
    fake = tmp_path / "fake"
    (fake / "stage2").mkdir(parents=True)
    (fake / "run.json").write_bytes((run / "run.json").read_bytes())
    (fake / "stage2" / "observer_kkl_opt_latent.pt").write_bytes(
        (run / "stage1" / "info_inv.pt").read_bytes())
    with pytest.raises(CheckpointError, match="'info_inv' checkpoint, expected 'kkl_observer'"):
        export_run(fake, out=tmp_path / "c")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(DeployError, match="exists and is not a directory"):
        export_run(run, out=blocker)
    with pytest.raises(DeployError, match="cannot write to --out"):
        export_run(run, out=blocker / "sub")
    # no compiler: the Python export and the C sources are still written
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    out = tmp_path / "nocc"
    with pytest.raises(CompilerNotFoundError, match="no C compiler found.*written to"):
        export_run(run, out=out, c=True)
    for name in ("step.casadi", "observer.json", "kkl_observer.c", "main.c"):
        assert (out / name).is_file(), name
    assert not (out / "main").exists()
    monkeypatch.setenv("CC", "no-such-compiler-xyz")
    with pytest.raises(CompilerNotFoundError, match="CC='no-such-compiler-xyz'"):
        find_c_compiler()


def test_ekf_step_matches_torch_ekf(trained):
    """The CasADi EKF step (Riccati update included) against the torch EKF."""
    system = trained["system"]
    Q, R = np.diag([1.0, 0.5]), 0.3
    f = ekf_step_function(system, Q, R)
    x0, xhat0 = draw_initial_states(system, 1, seed=13)
    plant = simulate_plant(system, x0, "M", n_steps=500, dt=DT, seed=13)
    xs_ref, Ss_ref = EKF(system, Q, R).simulate_with_cov(plant.y, xhat0, DT)
    x, S = xhat0[0].numpy(), np.eye(2)
    xs, Ss = [x], [S]
    for yk in plant.y[0].numpy():
        x, S = (np.asarray(v) for v in f(x, S, yk, DT))
        xs.append(x.ravel())
        Ss.append(S)
    assert _rel(np.array(xs), xs_ref[0].numpy()) < TRAJ_TOL
    assert _rel(np.array(Ss), Ss_ref[0].numpy()) < TRAJ_TOL
    fu = ekf_step_function(system, Q, R, input_matrix=[[0.0], [1.0]])
    a = fu(x, S, 0.3, 0.0, DT)
    b = f(x, S, 0.3, DT)
    assert np.array_equal(np.asarray(a[0]), np.asarray(b[0]))
    with pytest.raises(DeployError, match="input_matrix"):
        ekf_step_function(system, Q, R, input_matrix=np.ones((3, 1)))


def test_mpc_example_runs_short(tmp_path, capsys):
    """examples/mpc_vdp.py with the smoke preset and a short closed loop."""
    spec = importlib.util.spec_from_file_location("mpc_vdp", ROOT / "examples" / "mpc_vdp.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--preset", "smoke", "--work", str(tmp_path), "--t-final", "1.0",
                    "--horizon", "5"])
    out = capsys.readouterr().out
    assert set(res) == {"true state", "kkl", "kkl (input)", "ekf"}
    for r in res.values():
        assert np.isfinite(r["cost"]) and r["cost"] > 0
    assert res["true state"]["est_rmse"] == 0.0
    assert "closed-loop cost" in out


def test_observer_with_inputs_exports_to_casadi_and_c(tmp_path):
    """ż = φ̂(z, y, u): ``step(z, y, u, dt)`` over 2000 multisine-driven Test-M steps, P̂⁻¹ of
    the joint point (x, u), and the compiled C reading ``y u`` per line, against torch."""
    from kkl_casadi.evaluation.inputs import Multisine
    system = get_system("forced_vdp")
    run = tmp_path / "run"
    info, _ = train_info_inv(system, preset="smoke", out=run / "stage1", progress=False,
                         options={"epochs": 2})
    obs, _ = train_observer(system, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                            progress=False, out=run / "stage2", options={"dtype": "float64"})
    atomic_write_json(run / "run.json", {
        "system": "forced_vdp", "system_name": system.name, "fingerprint": system.fingerprint,
        "preset": "smoke", "seed": 0, "Q": np.eye(2), "R": np.eye(1), "compare_R": False})
    K = 2000
    x0, xhat0 = draw_initial_states(system, 1, seed=3)
    u = Multisine().sample(system, 1, K, DT, seed=4)
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=3, u=u)
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, DT, u=u)[0].numpy()
    F = to_casadi(obs)
    assert F["step"].name_in() == ["z", "y", "u", "dt"]
    z0 = np.asarray(F["T"](xhat0[0].numpy()))
    zs = np.hstack([z0, np.asarray(F["step"].mapaccum("roll", K)(
        z0, plant.y[0].numpy().T, u[0].numpy().T, np.full((1, K), DT)))])
    assert _rel(np.asarray(F["tau"].map(K + 1)(zs)).T, ref) < TRAJ_TOL
    P = to_casadi(info)
    xi = np.array([0.3, -1.2, 0.7])
    with torch.no_grad():
        Pref = info(torch.as_tensor(xi)[None])[0].numpy()
    assert _rel(np.asarray(P(xi)), Pref) < VALUE_TOL
    try:
        find_c_compiler()
    except CompilerNotFoundError:
        return
    res = export_run(run, variant="kkl_opt_latent", out=tmp_path / "c", c=True)
    assert res["nu"] == 1 and res["input_domain"] == [[-1.0], [1.0]]
    lines = "\n".join(f"{yk[0]:.17g} {uk[0]:.17g}"
                      for yk, uk in zip(plant.y[0].tolist(), u[0].tolist()))
    proc = subprocess.run([res["binary"]] + [f"{v:.17g}" for v in xhat0[0].tolist()],
                          input=lines + "\n", capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    got = np.array([[float(v) for v in ln.split()] for ln in proc.stdout.splitlines()])
    assert _rel(got, ref) < TRAJ_TOL
    bad = subprocess.run([res["binary"]], input="1\n", capture_output=True, text=True)
    assert bad.returncode == 1 and "expected 2 number" in bad.stderr
