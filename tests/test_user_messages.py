"""Messages that name both sides and the fix, in the Python API's and the CLI's own terms
(issue 43): a checkpoint loaded with the wrong system, a missing checkpoint, a user module
that cannot be imported, a NumPy array given to ``simulate``, a domain written as per-state
pairs, and the exported C main fed an input outside ``input_domain``.

Each test asserts that the message names what was given, what was expected, and what to
write or run instead.  Trainings are tiny (one epoch, three iterations) and shared by the
module.
"""

import logging
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
import pytest
import torch

from kkl_casadi import SymbolicSystem, systems
from kkl_casadi.errors import CheckpointError, InputTypeError, SystemDefinitionError
from kkl_casadi.evaluation.baselines import EKF, OpenLoop
from kkl_casadi.kkl import KKLObserver, build_model, load_observer, train_observer
from kkl_casadi.options import resolve_stage2_options
from kkl_casadi.riccati import load_info_inv, train_info_inv
from kkl_casadi.seeding import generator

TINY1 = {"epochs": 1, "polish_iters": 0}
TINY2 = {"iters": 3, "lm_steps": 0, "val_every": 3, "ckpt_every": 3}


@pytest.fixture(scope="module")
def vdp():
    return systems.get_system("vdp")


@pytest.fixture(scope="module")
def trained(vdp, tmp_path_factory):
    """A stage-1 folder and a stage-2 folder (kkl_opt) trained on vdp, in a run-like layout."""
    run = tmp_path_factory.mktemp("messages") / "run"
    info, _ = train_info_inv(vdp, preset="smoke", out=run / "stage1", progress=False,
                             options=TINY1)
    train_observer(vdp, info, 1.0, 1.0, variant="kkl_opt", preset="smoke", out=run / "stage2",
                   progress=False, options=TINY2)
    return run


def _one_line(msg: str) -> str:
    assert "\n" not in msg, msg
    return msg


# ------------------------------------------------------------------ 1. the wrong system
def test_load_observer_with_another_system_names_both_and_the_call(trained):
    path = trained / "stage2" / "observer_kkl_opt.pt"
    with pytest.raises(CheckpointError) as err:
        load_observer(path, systems.get_system("duffing"))
    msg = _one_line(str(err.value))
    assert "observer_kkl_opt.pt was trained for system 'vdp', not 'duffing'" in msg
    assert "load_observer(path, systems.get_system('vdp'))" in msg
    # Python terms only: no fingerprint hashes, no command-line advice
    assert "fingerprint" not in msg and "--out" not in msg


def test_load_observer_with_another_model_of_the_same_name(trained, vdp):
    x = ca.SX.sym("x", 2)
    other = SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0], domain=vdp.domain, name="vdp")
    with pytest.raises(CheckpointError) as err:
        load_observer(trained / "stage2", other, variant="kkl_opt")
    msg = _one_line(str(err.value))
    assert "another model of system 'vdp'" in msg and "f, h, state names or domain" in msg
    assert "systems.get_system('vdp')" in msg and "or retrain" in msg


def test_load_info_inv_with_another_system_or_value(trained):
    with pytest.raises(CheckpointError) as err:
        load_info_inv(trained / "stage1", system=systems.get_system("duffing"))
    msg = _one_line(str(err.value))
    assert "was trained for system 'vdp', not 'duffing'" in msg
    assert "load_info_inv(path, system=systems.get_system('vdp'))" in msg
    duff = systems.get_system("duffing")
    with pytest.raises(CheckpointError) as err:
        load_info_inv(trained / "stage1", expect={"fingerprint": duff.fingerprint})
    msg = _one_line(str(err.value))
    assert "trained for system 'vdp'" in msg and "that expect= asks for" in msg
    assert "systems.get_system('vdp').fingerprint" in msg and "train-info" in msg
    with pytest.raises(CheckpointError) as err:
        load_info_inv(trained / "stage1", expect={"R": np.eye(1) * 0.5})
    msg = _one_line(str(err.value))
    assert "trained with R=[[1.0]], but expect= asks for R=[[0.5]]" in msg
    assert "kkl-casadi train-info SYSTEM --R '[[0.5]]'" in msg
    assert "train_info_inv(system, Q, R" in msg
    # what matches still loads
    assert load_info_inv(trained / "stage1", system=systems.get_system("vdp"),
                         expect={"R": [[1.0]]}).meta["system"] == "vdp"


# ------------------------------------------------------------------ 3. no checkpoint file
def test_missing_checkpoints_say_what_to_run_or_pass(trained, tmp_path):
    with pytest.raises(CheckpointError) as err:
        load_info_inv(tmp_path / "nowhere")
    msg = _one_line(str(err.value))
    assert f"no checkpoint file at {tmp_path / 'nowhere'} (no such folder)" in msg
    assert f"kkl-casadi train-info SYSTEM --out {tmp_path / 'nowhere'}" in msg
    assert "train_info_inv(system, Q, R, out=" in msg and "check the path" in msg
    # the run folder instead of its stage-1 folder: the folder to pass
    with pytest.raises(CheckpointError) as err:
        load_info_inv(trained)
    msg = _one_line(str(err.value))
    assert "looks like a run folder" in msg and f"pass {trained / 'stage1'}" in msg
    # stage 2: a variant the folder does not hold, a run folder, nothing at all
    with pytest.raises(CheckpointError) as err:
        load_observer(trained / "stage2", variant="kkl_contract")
    msg = _one_line(str(err.value))
    assert "observer_kkl_contract.pt" in msg and "holds the variant(s) kkl_opt" in msg
    assert "kkl-casadi train-observer SYSTEM --info STAGE1 --variant kkl_contract" in msg
    with pytest.raises(CheckpointError) as err:
        load_observer(trained, variant="kkl_opt")
    msg = _one_line(str(err.value))
    assert "looks like a run folder" in msg
    assert str(trained / "stage2" / "observer_kkl_opt.pt") in msg
    with pytest.raises(CheckpointError) as err:
        load_observer(tmp_path / "none" / "observer_kkl_opt.pt")
    msg = _one_line(str(err.value))
    assert "does not exist" in msg and "kkl-casadi run SYSTEM" in msg
    assert "train_observer(system, info_inv, Q, R, variant='kkl_opt'" in msg
    with pytest.raises(CheckpointError) as err:
        load_observer(trained / "stage2")
    msg = _one_line(str(err.value))
    assert "pass variant=" in msg and "variant='kkl_opt'" in msg


def test_cli_missing_info_folder_is_one_line_with_the_next_step(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "kkl_casadi", "train-observer", "vdp",
                           "--info", str(tmp_path / "vdp_info"), "--out",
                           str(tmp_path / "obs"), "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("kkl-casadi: error: no checkpoint file at")
    assert "kkl-casadi train-info SYSTEM --out" in err[0]


# ------------------------------------------------------------------ 2. a user module
def test_user_module_not_found_says_where_to_run_from(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemDefinitionError) as err:
        systems.get_system("my_plants_not_here:pendulum")
    msg = _one_line(str(err.value))
    assert ("cannot import module 'my_plants_not_here' (system 'my_plants_not_here:pendulum'):"
            " run from the folder that holds my_plants_not_here.py, or add that folder to "
            "PYTHONPATH") in msg
    with pytest.raises(SystemDefinitionError) as err:
        systems.get_system("sub/my_plants.py:pendulum")
    msg = _one_line(str(err.value))
    assert "names a file" in msg and "(cd sub)" in msg and "write my_plants:pendulum" in msg


def test_user_module_missing_dependency_and_missing_function(tmp_path, monkeypatch):
    (tmp_path / "my_dep_plants.py").write_text("import no_such_dependency_xyz\n")
    (tmp_path / "my_fn_plants.py").write_text("def pendulum():\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(SystemDefinitionError) as err:
        systems.get_system("my_dep_plants:f")
    msg = _one_line(str(err.value))
    assert "it imports 'no_such_dependency_xyz', which cannot be found" in msg
    assert "install it" in msg and "PYTHONPATH" not in msg
    with pytest.raises(SystemDefinitionError) as err:
        systems.get_system("my_fn_plants:pendulm")
    msg = _one_line(str(err.value))
    assert "no callable 'pendulm'" in msg and "its functions: pendulum" in msg


def test_cli_user_module_not_found(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "kkl_casadi", "train-info", "my_plants:pendulum",
                           "--out", str(tmp_path / "o"), "--quiet"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert err == ["kkl-casadi: error: cannot import module 'my_plants' (system "
                   "'my_plants:pendulum'): run from the folder that holds my_plants.py, or "
                   "add that folder to PYTHONPATH (in Python: sys.path.append(folder))"]
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ 4. NumPy into simulate
@pytest.fixture(scope="module")
def untrained(vdp):
    cfg = resolve_stage2_options("smoke")
    model = build_model(vdp.nx, vdp.ny, vdp.domain, cfg, "noderen", generator(0))
    return KKLObserver(model, "kkl_opt", system=vdp)


def test_simulate_accepts_numpy_arrays(untrained, vdp):
    rng = np.random.default_rng(0)
    y, x0 = rng.normal(size=(2, 6, 1)), rng.normal(size=(2, 2))
    got = untrained.simulate(y, x0, 0.01)
    ref = untrained.simulate(torch.as_tensor(y), torch.as_tensor(x0), 0.01)
    assert isinstance(got, torch.Tensor) and got.dtype == untrained.dtype
    assert torch.equal(got, ref)
    z = untrained.simulate_latent(y, np.zeros((2, untrained.nz)), 0.01)
    assert z.shape == (2, 6, untrained.nz)   # one latent state per sample
    # the baselines inherit it from Observer; a tensor argument sets the dtype
    for obs in (EKF(vdp, Q=np.eye(2), R=1.0), OpenLoop(vdp)):
        a = obs.simulate(y, x0, 0.01)
        b = obs.simulate(torch.as_tensor(y), torch.as_tensor(x0), 0.01)
        assert torch.equal(a, b)
        assert obs.simulate(y, torch.as_tensor(x0, dtype=torch.float32), 0.01).dtype == \
            torch.float32


def test_simulate_refuses_other_types_with_the_conversion(untrained, vdp):
    x0 = torch.zeros(1, 2, dtype=torch.float64)
    for obs in (untrained, EKF(vdp, Q=np.eye(2), R=1.0)):
        with pytest.raises(InputTypeError) as err:
            obs.simulate([[[0.1]]], x0, 0.01)
        msg = _one_line(str(err.value))
        assert "y must be a torch tensor (B, N, 1); got a list: use torch.as_tensor(y" in msg


# ------------------------------------------------------------------ 5. per-state pairs
def _make(nx, **kw):
    x = ca.SX.sym("x", nx)
    return SymbolicSystem(x, -x, x[0], name="p", **kw)


def test_per_state_pairs_are_refused_for_nx_not_2():
    with pytest.raises(SystemDefinitionError) as err:
        _make(3, domain=[(-1, 1), (-2, 2), (-3, 3)])
    msg = _one_line(str(err.value))
    assert "per-state (lo, hi) pairs" in msg
    assert "domain=([lo1, lo2, lo3], [hi1, hi2, hi3])" in msg
    assert "here domain=([-1, -2, -3], [1, 2, 3])" in msg
    with pytest.raises(SystemDefinitionError, match=r"here domain=\(\[-1\], \[1\]\)"):
        _make(1, domain=[(-1, 1)])


def test_per_state_pairs_on_two_states():
    # read as (lower, upper) they are no box: the error gives the per-state form's spelling
    with pytest.raises(SystemDefinitionError) as err:
        _make(2, domain=[(-1, 1), (-2, 2)])
    msg = _one_line(str(err.value))
    assert "x1 in [-1, 1], x2 in [-2, 2]" in msg and "write domain=([-1, -2], [1, 2])" in msg


def test_ambiguous_two_state_box_warns_with_both_readings(caplog):
    with caplog.at_level(logging.WARNING, logger="kkl_casadi.systems.symbolic"):
        with pytest.warns(UserWarning) as rec:
            s = _make(2, domain=[(0, 1), (2, 3)])
    np.testing.assert_array_equal(s.domain[0], [0, 1])   # the (lower, upper) reading
    assert len(rec) == 1                                 # not again for the default init_box
    msg = _one_line(str(rec[0].message))
    assert rec[0].filename == __file__                   # points at the user's call
    assert "x1 in [0, 2], x2 in [1, 3]" in msg and "x1 in [0, 1], x2 in [2, 3]" in msg
    assert "domain=dict(lower=[0, 1], upper=[2, 3])" in msg
    assert "domain=dict(lower=[0, 2], upper=[1, 3])" in msg
    assert msg in caplog.text
    # the unambiguous spellings are silent and give the same box
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        a = _make(2, domain=dict(lower=[0, 1], upper=[2, 3]))
        b = _make(2, domain=(np.array([0.0, 1.0]), np.array([2.0, 3.0])))
        c = _make(2, domain=([-1, -2], [1, 2]))
    assert a.fingerprint == b.fingerprint == s.fingerprint
    assert c.domain[1].tolist() == [1.0, 2.0]


def test_the_catalogue_stays_silent():
    proc = subprocess.run(
        [sys.executable, "-W", "error", "-c",
         "from kkl_casadi import systems; [systems.get_system(n) for n in systems.CATALOGUE]"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == "", proc.stderr


# ------------------------------------------------------------------ 6. the C main and U
def test_c_main_refuses_u_outside_input_domain(tmp_path):
    from kkl_casadi.torch_to_casadi import to_casadi
    from kkl_casadi.torch_to_casadi.errors import CompilerNotFoundError
    from kkl_casadi.torch_to_casadi.files import build_c, find_c_compiler, write_c_sources
    try:
        find_c_compiler()
    except CompilerNotFoundError:
        pytest.skip("no C compiler")
    s = systems.get_system("forced_vdp")
    model = build_model(s.nx, s.ny, s.domain, resolve_stage2_options("smoke"), "linear",
                        generator(0), input_domain=s.input_domain)
    obs = KKLObserver(model, "kkl_opt_latent", system=s)
    lo, hi = s.domain
    meta = {"variant": obs.name, "system": s.name, "nx": s.nx, "ny": s.ny, "nz": obs.nz,
            "dt": 0.01, "xhat0_default": (0.5 * (lo + hi)).tolist(), "nu": s.nu,
            "input_domain": [b.tolist() for b in s.input_domain]}
    write_c_sources(tmp_path, to_casadi(obs, name="kkl"), meta)
    main = str(build_c(tmp_path))
    u_max = float(s.input_domain[1][0])

    def run(text):
        return subprocess.run([main], input=text, capture_output=True, text=True, timeout=60)

    # each line: t, y, u
    ok = run(f"0 0.1 {u_max}\n0.01 0.2 {-u_max}\n")
    assert ok.returncode == 0 and len(ok.stdout.splitlines()) == 2, ok.stderr  # one per line
    bad = run(f"0 0.1 0.0\n0.01 0.2 {1.5 * u_max}\n0.02 0.3 0.0\n")
    assert bad.returncode == 1 and len(bad.stdout.splitlines()) == 1   # x̂_0, then stop
    err = bad.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"line 2: u_1 = {1.5 * u_max:g} leaves "
                                               f"input_domain [{-u_max:g}, {u_max:g}]")
    assert "scale the input into U, or retrain with a wider input_domain" in err[0]
    nan = run("0 0.1 nan\n")
    assert nan.returncode == 1 and "u_1 = nan is not finite" in nan.stderr
    # the same refusal as the torch observer's
    with pytest.raises(Exception, match="u leaves input_domain"):
        obs.simulate(torch.zeros(1, 1, 1), torch.zeros(1, 2), 0.01,
                     u=torch.full((1, 1, 1), 1.5 * u_max))
