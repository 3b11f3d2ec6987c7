"""kkl_casadi.torch_to_casadi: torch → CasADi SX → C, exact against the trained torch models.

References: the torch models themselves (``KKLObserver.simulate`` / ``simulate_latent``, the
modules' ``forward``), an RK4 step with y linear over the step written out here,
``torch.func.jacrev`` for first derivatives, the torch filters (``EKF``, ``EKFContinuous``), a
discrete Kalman filter written out here on a linear plant, and a C compiler for the generated
code.  Every observer is trained (smoke preset, float64) so the skip paths, biases and
injections are away from their initial values.

The sample alignment is that of protocol version 2 (docs/design.md): y_0 … y_{N-1} at
t_0 … t_{N-1} give N estimates, the one at t_k from y_0 … y_k; the exported ``step`` goes from
t_k to t_{k+1} once y_{k+1} has arrived, ``step(z, y_prev = y_k, y = y_{k+1}, [u_k,] dt)``.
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
from kkl_casadi.torch_to_casadi import (CompilerNotFoundError, DeployError,
                                        ekf_ct_step_function, ekf_step_function,
                                        find_c_compiler)
from kkl_casadi.errors import CheckpointError, KKLError
from kkl_casadi.evaluation import EKF
from kkl_casadi.evaluation.baselines import EKFContinuous
from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
from kkl_casadi.kkl import KKLObserver, NodeREN, load_observer, train_observer
from kkl_casadi.riccati import ConstantInfoInv, train_info_inv
from kkl_casadi.storage import atomic_write_json
from kkl_casadi.systems import get_system, linear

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
    """x in the domain box enlarged by 1.5, z around T̂(x) and beyond, y and y_prev (the
    sample before) in [-5, 5]."""
    rng = np.random.default_rng(seed)
    lo, hi = system.domain
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = c + 1.5 * r * rng.uniform(-1, 1, (n, system.nx))
    with torch.no_grad():
        zt = obs.model.T(torch.as_tensor(x)).numpy()
    z = zt + rng.normal(size=zt.shape) * (0.3 * zt.std(0) + 0.1)
    y = rng.uniform(-5, 5, (n, system.ny))
    y_prev = rng.uniform(-5, 5, (n, system.ny))
    return x, z, y, y_prev


def _rk4_linear_y(phi, z, y_prev, y, h):
    """The reference step: classical RK4 of ż = φ̂(z, y(t)) over [0, h] with y linear from
    y_prev to y, written out (stages at y_prev, the midpoint twice, y)."""
    y_mid = 0.5 * (y_prev + y)
    k1 = phi(z, y_prev)
    k2 = phi(z + 0.5 * h * k1, y_mid)
    k3 = phi(z + 0.5 * h * k2, y_mid)
    k4 = phi(z + h * k3, y)
    return z + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _roll(F, z0, y, h, u=None):
    """``step`` rolled through the samples ``y (N, ny)`` from ``z0`` at t_0 (``u (N, nu)``:
    u_k held over [t_k, t_{k+1}]): the latent states at the N sample times, ``(nz, N)``."""
    n = y.shape[0] - 1
    args = [z0, y[:-1].T, y[1:].T] + ([] if u is None else [u[:-1].T])
    rolled = F["step"].mapaccum("roll", n)(*args, np.full((1, n), h))
    return np.hstack([np.asarray(z0).reshape(-1, 1), np.asarray(rolled)])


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
    assert F["step"].name_in() == ["z", "y_prev", "y", "dt"]
    x, z, y, yp = _points(system, obs)
    X, Z, Y, YP = (torch.as_tensor(a) for a in (x, z, y, yp))
    with torch.no_grad():
        ref = {"T": obs.model.T(X).numpy(), "tau": obs.model.tau(Z).numpy(),
               "phi": obs.model.phi(Z, Y).numpy()}
        for h in (DT, 0.1):
            # two samples (y_prev, y): simulate_latent's second state is one step
            ref[f"step{h}"] = obs.simulate_latent(torch.stack([YP, Y], 1), Z, h)[:, 1].numpy()
            ref[f"rk4{h}"] = _rk4_linear_y(obs.model.phi, Z, YP, Y, h).numpy()
            ref[f"held{h}"] = _rk4_linear_y(obs.model.phi, Z, Y, Y, h).numpy()
    got = {"T": _cmap(F["T"], x)[0], "tau": _cmap(F["tau"], z)[0],
           "phi": _cmap(F["phi"], z, y)[0]}
    for h in (DT, 0.1):
        hs = np.full((len(z), 1), h)
        got[f"step{h}"] = got[f"rk4{h}"] = _cmap(F["step"], z, yp, y, hs)[0]
        got[f"held{h}"] = _cmap(F["step"], z, y, y, hs)[0]   # y_prev = y: y held
    # the interpolation matters: with y_prev ≠ y the step is not the held-y step
    assert _rel(got["step0.1"], ref["held0.1"]) > 1e-6
    errs = {k: _rel(got[k], ref[k]) for k in ref}
    print(f"\n[values] {key}: " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert max(errs.values()) < VALUE_TOL, errs


@pytest.mark.parametrize("key", list(CASES))
def test_jacobians_match_autograd(trained, key):
    system, obs = trained["system"], trained["observers"][key]
    F = to_casadi(obs)
    x, z, y, yp = _points(system, obs, n=40, seed=1)
    X, Z, Y, YP = (torch.as_tensor(a) for a in (x, z, y, yp))
    m = obs.model

    def step(zz, pp, yy):
        return _rk4_linear_y(m.phi, zz, pp, yy, DT)

    ref = {"T/x": vmap(jacrev(m.T))(X), "tau/z": vmap(jacrev(m.tau))(Z)}
    ref["phi/z"], ref["phi/y"] = vmap(jacrev(lambda a, b: m.phi(a, b), argnums=(0, 1)))(Z, Y)
    ref["step/z"], ref["step/y_prev"], ref["step/y"] = vmap(
        jacrev(step, argnums=(0, 1, 2)))(Z, YP, Y)
    xs, zs, ys = (ca.SX.sym(n, k) for n, k in (("x", obs.nx), ("z", obs.nz), ("y", obs.ny)))
    ps = ca.SX.sym("y_prev", obs.ny)
    e_phi, e_step = F["phi"](zs, ys), F["step"](zs, ps, ys, DT)
    J = {"T/x": ca.Function("j", [xs], [ca.jacobian(F["T"](xs), xs)]),
         "tau/z": ca.Function("j", [zs], [ca.jacobian(F["tau"](zs), zs)]),
         "phi/z": ca.Function("j", [zs, ys], [ca.jacobian(e_phi, zs)]),
         "phi/y": ca.Function("j", [zs, ys], [ca.jacobian(e_phi, ys)]),
         "step/z": ca.Function("j", [zs, ps, ys], [ca.jacobian(e_step, zs)]),
         "step/y_prev": ca.Function("j", [zs, ps, ys], [ca.jacobian(e_step, ps)]),
         "step/y": ca.Function("j", [zs, ps, ys], [ca.jacobian(e_step, ys)])}
    args = {"T/x": (x,), "tau/z": (z,), "step/z": (z, yp, y), "step/y_prev": (z, yp, y),
            "step/y": (z, yp, y)}
    errs = {}
    for k, f in J.items():
        pts = args.get(k, (z, y))
        got = np.stack([np.asarray(f(*(p[i] for p in pts))) for i in range(len(pts[0]))])
        errs[k] = _rel(got, ref[k].detach().numpy())
    print(f"\n[jacobians] {key}: " + ", ".join(f"{k} {v:.2e}" for k, v in errs.items()))
    assert max(errs.values()) < JAC_TOL, errs


@pytest.mark.parametrize("key", list(CASES))
def test_trajectory_matches_simulate(trained, key):
    """3000 Test-M steps of ``step`` (and ``tau``) against simulate / simulate_latent: the
    K + 1 samples y_0 … y_K give K + 1 estimates, x̂_0 = τ̂(T̂(x̂0)) before any step."""
    system, obs = trained["system"], trained["observers"][key]
    F = to_casadi(obs)
    K = 3000
    x0, xhat0 = draw_initial_states(system, 2, seed=5)
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=5)
    assert plant.y.shape == (2, K + 1, 1)
    with torch.no_grad():
        xs_ref = obs.simulate(plant.y, xhat0, DT).numpy()
        zs_ref = obs.simulate_latent(plant.y, obs.model.T(xhat0), DT).numpy()
    assert xs_ref.shape == (2, K + 1, 2)
    tau = F["tau"].map(K + 1)
    ez, ex = 0.0, 0.0
    for b in range(2):
        z0 = np.asarray(F["T"](xhat0[b].numpy()))
        zs = _roll(F, z0, plant.y[b].numpy(), DT)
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
    x, z, y, yp = _points(trained["system"], obs, n=50, seed=3)
    ys = torch.as_tensor(np.stack([yp, y], 1))
    with torch.no_grad():
        ref = obs64.simulate_latent(ys, torch.as_tensor(z), DT)
        ref32 = obs32.simulate_latent(ys, torch.as_tensor(z), DT)
    got = _cmap(F["step"], z, yp, y, np.full((50, 1), DT))[0]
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
    assert meta["format"] == "kkl-casadi-deploy/2" and meta["protocol_version"] == 2
    # the step's inputs in their order, with their shapes
    assert meta["functions"]["step"]["name"] == "kkl_step"
    assert list(meta["functions"]["step"]["inputs"].items()) == [
        ("z", [4, 1]), ("y_prev", [1, 1]), ("y", [1, 1]), ("dt", [1, 1])]
    assert meta["functions"]["step"]["outputs"] == {"z_next": [4, 1]}
    assert "step(z, y_{k-1}, y_k, dt)" in meta["usage"]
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
        "for yp, yk in zip(a['y'][:-1], a['y'][1:]):\n"
        "    z = step(z, yp, yk, a['dt']); xs.append(tau(z).full().ravel().tolist())\n"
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
    assert np.shape(got["x"]) == ref.shape == (201, 2)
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
    # one line per sample: t_k, then y_k (the times 0, dt, 2 dt, ... of the plant)
    samples = [" ".join(f"{v:.17g}" for v in [k * DT] + yk)
               for k, yk in enumerate(plant.y[0].tolist())]
    assert len(samples) == K + 1
    args = [str(binary)] + [f"{v:.17g}" for v in xhat0[0].tolist()]

    def run_main(text):
        proc = subprocess.run(args, input=text, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0, proc.stderr
        return np.array([[float(v) for v in ln.split()] for ln in proc.stdout.splitlines()])

    # a header, comments and blank lines are no samples: neither a line out nor a step
    text = ("t,y1\n# y\n" + "\n".join(samples[:5]) + "\n\n# more\n" + "\n".join(samples[5:])
            + "\n")
    got = run_main(text)
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, DT)[0].numpy()
        first = obs.model.tau(obs.model.T(xhat0))[0].numpy()
    assert got.shape == ref.shape == (K + 1, 2)   # one line per sample
    err = _rel(got, ref)
    print(f"\n[compiled C] {run_key}/{variant}: {K + 1} samples, max rel error {err:.2e}")
    assert err < TRAJ_TOL
    # one sample: x̂_0 = τ̂(T̂(x̂0)), whatever y_0; no sample: no line
    for y0 in (samples[0], "0.5 123.5"):
        one = run_main(y0 + "\n")
        assert one.shape == (1, 2) and _rel(one[0], first) < VALUE_TOL
    assert run_main("").shape == (0,) and run_main("# nothing\n\n").shape == (0,)
    # irregular times: the C main steps by t_k - t_{k-1}, as simulate does with dt = diff(t)
    t = np.concatenate([[0.0], np.cumsum(DT * np.random.default_rng(5).uniform(0.5, 1.5,
                                                                           K))])
    irregular = [" ".join(f"{v:.17g}" for v in [tk] + yk)
                 for tk, yk in zip(t.tolist(), plant.y[0].tolist())]
    got = run_main("\n".join(irregular) + "\n")
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, np.diff(t))[0].numpy()
    assert _rel(got, ref) < TRAJ_TOL
    for text, match in (("1 2 3\n", "expected 2 numbers"), ("t,y\nt,y\n", "expected 2"),
                        ("0.5 1.o\n", "expected 2"),         # a typo is no header
                        ("0 1\n0 2\n", "does not increase"), ("nan 1\n", "not finite")):
        bad = subprocess.run([str(binary)], input=text, capture_output=True, text=True)
        assert bad.returncode == 1 and match in bad.stderr, (text, bad.stderr)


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


def _ekf_runs(system, K, seed, *, inputs=False):
    """A Test-M trajectory of ``system`` (K + 1 samples; with ``inputs`` a multisine u of
    K + 1 samples) and its x̂0."""
    from kkl_casadi.evaluation.inputs import Multisine
    x0, xhat0 = draw_initial_states(system, 1, seed=seed)
    u = Multisine().sample(system, 1, K + 1, DT, seed=seed + 1) if inputs else None
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=seed, u=u)
    return plant.y, xhat0, u


def _run_ekf_step(f, y, xhat0, u=None):
    """The CasADi sampled-data EKF through the samples: x̂_{k|k}, S_{k|k} per sample."""
    x, S = xhat0[0].numpy(), np.eye(xhat0.shape[1])
    xs, Ss = [], []
    for k, yk in enumerate(y[0].numpy()):
        extra = [] if u is None else [u[0, k].numpy()]
        xf, Sf, x, S = (np.asarray(v) for v in f(x, S, yk, *extra, DT))
        xs.append(xf.ravel())
        Ss.append(Sf)
    return np.array(xs), np.array(Ss)


def _run_ekf_ct_step(f, y, xhat0, u=None):
    """The CasADi continuous-time EKF through the samples: (x̂, S) at each sample time."""
    x, S = xhat0[0].numpy(), np.eye(xhat0.shape[1])
    xs, Ss = [x], [S]
    yy = y[0].numpy()
    for k in range(len(yy) - 1):
        extra = [] if u is None else [u[0, k].numpy()]
        x, S = (np.asarray(v) for v in f(x, S, yy[k], yy[k + 1], *extra, DT))
        xs.append(x.ravel())
        Ss.append(S)
    return np.array(xs), np.array(Ss)


def test_ekf_step_matches_torch_ekf(trained):
    """The CasADi sampled-data EKF step (update with y_k, prediction to t_{k+1}) against the
    torch ``EKF``, step by step over 500 Test-M steps; with an input both ways (the system's
    own, and ``input_matrix`` on the autonomous model) against the torch EKF of forced_vdp."""
    system = trained["system"]
    Q, R = np.diag([1.0, 0.5]), 0.3
    f = ekf_step_function(system, Q, R)
    assert f.name_in() == ["x", "S", "y", "dt"]
    assert f.name_out() == ["xhat", "S_filtered", "x_next", "S_next"]
    y, xhat0, _ = _ekf_runs(system, 500, 13)
    xs_ref, Ss_ref = EKF(system, Q, R).simulate_with_cov(y, xhat0, DT)
    xs, Ss = _run_ekf_step(f, y, xhat0)
    assert xs.shape == tuple(xs_ref[0].shape) == (501, 2)
    ex, eS = _rel(xs, xs_ref[0].numpy()), _rel(Ss, Ss_ref[0].numpy())
    print(f"\n[ekf step] x̂ {ex:.2e}, S {eS:.2e}")
    assert ex < TRAJ_TOL and eS < TRAJ_TOL, (ex, eS)
    # known input: forced_vdp is vdp with u on the second state and h = x₁
    forced = get_system("forced_vdp")
    B = [[0.0], [1.0]]
    y, xhat0, u = _ekf_runs(forced, 500, 17, inputs=True)
    xs_ref, Ss_ref = EKF(forced, Q, R).simulate_with_cov(y, xhat0, DT, u)
    for label, fu in (("own input", ekf_step_function(forced, Q, R)),
                      ("input_matrix", ekf_step_function(system, Q, R, input_matrix=B))):
        assert fu.name_in() == ["x", "S", "y", "u", "dt"], label
        xs, Ss = _run_ekf_step(fu, y, xhat0, u)
        assert _rel(xs, xs_ref[0].numpy()) < TRAJ_TOL, label
        assert _rel(Ss, Ss_ref[0].numpy()) < TRAJ_TOL, label
    fu = ekf_step_function(system, Q, R, input_matrix=B)
    x, S = np.array([0.4, -1.1]), np.array([[0.8, 0.1], [0.1, 0.5]])
    a0, a1, b = fu(x, S, 0.3, 0.0, DT), fu(x, S, 0.3, 0.7, DT), f(x, S, 0.3, DT)
    for i in range(4):  # u = 0 is the autonomous step
        assert np.array_equal(np.asarray(a0[i]), np.asarray(b[i]))
    for i in (0, 1):    # h does not see u: the update does not depend on it
        assert np.array_equal(np.asarray(a1[i]), np.asarray(a0[i]))
    assert not np.allclose(np.asarray(a1[2]), np.asarray(a0[2]))   # the prediction does
    with pytest.raises(DeployError, match="input_matrix"):
        ekf_step_function(system, Q, R, input_matrix=np.ones((3, 1)))
    with pytest.raises(DeployError, match="own known input"):
        ekf_step_function(forced, Q, R, input_matrix=B)
    with pytest.raises(DeployError, match="SymbolicSystem"):
        ekf_step_function(system.to_torch(), Q, R)


def test_ekf_step_is_the_discrete_kalman_filter_on_a_linear_plant():
    """On ẋ = Ax, y = Cx the step is the discrete Kalman filter of the RK4 transition matrix
    Φ = Σ_{j≤4} (hA)^j / j!, with R_d = R/h and Q_d = Q h, written out here in NumPy."""
    A = np.array([[0.0, 1.0, 0.0], [-2.0, -0.3, 1.0], [0.5, 0.0, -1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    system = linear(A, C)
    Q = np.array([[0.5, 0.1, 0.0], [0.1, 0.8, 0.0], [0.0, 0.0, 0.2]])
    R = np.array([[0.3, 0.05], [0.05, 0.6]])
    f = ekf_step_function(system, Q, R)
    rng = np.random.default_rng(21)
    for h in (DT, 0.1):
        hA = h * A
        Phi = np.eye(3) + hA + hA @ hA / 2 + hA @ hA @ hA / 6 + hA @ hA @ hA @ hA / 24
        Rd, Qd = R / h, Q * h
        for _ in range(20):
            x, y = rng.normal(size=3), rng.normal(size=2)
            L = rng.normal(size=(3, 3))
            S = L @ L.T + 0.1 * np.eye(3)
            K = S @ C.T @ np.linalg.inv(C @ S @ C.T + Rd)
            xf = x + K @ (y - C @ x)
            Sf = S - K @ C @ S                    # = the Joseph form at the optimal gain
            ref = (xf, Sf, Phi @ xf, Phi @ Sf @ Phi.T + Qd)
            got = [np.asarray(v) for v in f(x, S, y, h)]
            for i, (g, r) in enumerate(zip(got, ref)):
                assert _rel(g.reshape(r.shape), r) < 1e-12, (h, i)


def test_ekf_ct_step_matches_torch_ekf_continuous(trained):
    """The CasADi continuous-time EKF step (y linear over the step, Riccati update included)
    against the torch ``EKFContinuous``, 500 Test-M steps; with an input both ways."""
    system = trained["system"]
    Q, R = np.diag([1.0, 0.5]), 0.3
    f = ekf_ct_step_function(system, Q, R)
    assert f.name_in() == ["x", "S", "y_prev", "y", "dt"]
    assert f.name_out() == ["x_next", "S_next"]
    y, xhat0, _ = _ekf_runs(system, 500, 13)
    xs_ref, Ss_ref = EKFContinuous(system, Q, R).simulate_with_cov(y, xhat0, DT)
    xs, Ss = _run_ekf_ct_step(f, y, xhat0)
    assert xs.shape == tuple(xs_ref[0].shape) == (501, 2)
    ex, eS = _rel(xs, xs_ref[0].numpy()), _rel(Ss, Ss_ref[0].numpy())
    print(f"\n[ekf_ct step] x̂ {ex:.2e}, S {eS:.2e}")
    assert ex < TRAJ_TOL and eS < TRAJ_TOL, (ex, eS)
    # y_prev = y is the step with y held; y_prev ≠ y is not
    x, S = np.array([0.4, -1.1]), np.array([[0.8, 0.1], [0.1, 0.5]])
    held = np.asarray(f(x, S, 0.3, 0.3, 0.1)[0])
    assert not np.allclose(np.asarray(f(x, S, -0.5, 0.3, 0.1)[0]), held)
    forced = get_system("forced_vdp")
    B = [[0.0], [1.0]]
    y, xhat0, u = _ekf_runs(forced, 500, 17, inputs=True)
    xs_ref, Ss_ref = EKFContinuous(forced, Q, R).simulate_with_cov(y, xhat0, DT, u)
    for label, fu in (("own input", ekf_ct_step_function(forced, Q, R)),
                      ("input_matrix", ekf_ct_step_function(system, Q, R, input_matrix=B))):
        assert fu.name_in() == ["x", "S", "y_prev", "y", "u", "dt"], label
        xs, Ss = _run_ekf_ct_step(fu, y, xhat0, u)
        assert _rel(xs, xs_ref[0].numpy()) < TRAJ_TOL, label
        assert _rel(Ss, Ss_ref[0].numpy()) < TRAJ_TOL, label
    with pytest.raises(DeployError, match="input_matrix"):
        ekf_ct_step_function(system, Q, R, input_matrix=np.ones((3, 1)))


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
    """ż = φ̂(z, y, u): ``step(z, y_prev, y, u, dt)`` (u = u_k held over [t_k, t_{k+1}]) over
    2000 multisine-driven Test-M steps, P̂⁻¹ of the joint point (x, u), and the compiled C
    reading ``y_k u_k`` per line (one estimate per line), against torch."""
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
    u = Multisine().sample(system, 1, K + 1, DT, seed=4)   # u_0 … u_K, one per sample
    plant = simulate_plant(system, x0, "M", n_steps=K, dt=DT, seed=3, u=u)
    with torch.no_grad():
        ref = obs.simulate(plant.y, xhat0, DT, u=u)[0].numpy()
    assert ref.shape == (K + 1, 2)
    F = to_casadi(obs)
    assert F["step"].name_in() == ["z", "y_prev", "y", "u", "dt"]
    z0 = np.asarray(F["T"](xhat0[0].numpy()))
    zs = _roll(F, z0, plant.y[0].numpy(), DT, u=u[0].numpy())
    assert _rel(np.asarray(F["tau"].map(K + 1)(zs)).T, ref) < TRAJ_TOL
    # the step holds u_k: the same step with u_{k+1} in its place is another one
    zp, yp, yk = zs[:, 100], plant.y[0, 100].numpy(), plant.y[0, 101].numpy()
    assert np.allclose(np.asarray(F["step"](zp, yp, yk, u[0, 100].numpy(), DT)).ravel(),
                       zs[:, 101], rtol=1e-12, atol=1e-12)
    assert not np.allclose(np.asarray(F["step"](zp, yp, yk, u[0, 101].numpy(), DT)).ravel(),
                           zs[:, 101], rtol=1e-12, atol=1e-12)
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
    assert list(res["functions"]["step"]["inputs"]) == ["z", "y_prev", "y", "u", "dt"]
    assert "step(z, y_{k-1}, y_k, u_{k-1}, dt)" in res["usage"]
    lines = "\n".join(f"{k * DT:.17g},{yk[0]:.17g},{uk[0]:.17g}"
                      for k, (yk, uk) in enumerate(zip(plant.y[0].tolist(), u[0].tolist())))
    proc = subprocess.run([res["binary"]] + [f"{v:.17g}" for v in xhat0[0].tolist()],
                          input=lines + "\n", capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    got = np.array([[float(v) for v in ln.split()] for ln in proc.stdout.splitlines()])
    assert got.shape == ref.shape
    assert _rel(got, ref) < TRAJ_TOL
    bad = subprocess.run([res["binary"]], input="0 1\n", capture_output=True, text=True)
    assert bad.returncode == 1 and "expected 3 numbers" in bad.stderr
