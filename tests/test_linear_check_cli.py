"""``python -m linear_check SYSTEM.json [--json]`` via subprocess, and linearize_and_check."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import linear_check as lc

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "linear_check" / "examples").glob("*.json"))


def run(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "linear_check", *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)


def run_inproc(capsys, *args):
    """The same entry point in-process (subprocess start-up costs ~3 s per call)."""
    from linear_check.__main__ import main
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, cap.out, cap.err)


SUBPROCESS = {"vdp_linearized_nz4.json", "vdp_heuristic_bessel.json"}


def test_examples_json_contract(capsys):
    names = {p.name for p in EXAMPLES}
    assert {"harmonic_oscillator.json", "double_integrator.json", "vdp_linearized.json",
            "two_mass_4state.json"} <= names
    for path in EXAMPLES:
        p = run(path, "--json") if path.name in SUBPROCESS else run_inproc(capsys, path, "--json")
        out = json.loads(p.stdout)
        for key in ("S", "P", "K", "T", "F", "G", "checks", "passed"):
            assert key in out, (path.name, key)
        for c in out["checks"].values():
            assert set(c) == {"value", "tol", "passed"}
        assert out["passed"] == all(c["passed"] for c in out["checks"].values())
        assert p.returncode == (0 if out["passed"] else 1), (path.name, p.stderr)
        kw = lc.load_system(path)
        ref = lc.solve_filter_are(kw["A"], kw["C"], kw["Q"], kw["R"])
        np.testing.assert_allclose(out["S"], ref.S, rtol=1e-12)
        np.testing.assert_allclose(out["K"], ref.K_opt, rtol=1e-12)
        np.testing.assert_allclose(np.array(out["P"]) @ np.array(out["S"]),
                                   np.eye(len(out["S"])), atol=1e-10)
        expect_pass = "heuristic" not in path.name
        assert out["passed"] is expect_pass, path.name


def test_vdp_values_and_nz4():
    out = json.loads(run(ROOT / "linear_check/examples/vdp_linearized_nz4.json", "--json").stdout)
    assert np.array(out["T"]).shape == (4, 2) and np.array(out["F"]).shape == (4, 4)
    # S for A = [[0,1],[-1,1]], C = [1,0], Q = I, R = 1 (python-control / scipy agree)
    np.testing.assert_allclose(out["S"], [[2.8612097182041, 3.5932605257862],
                                          [3.5932605257862, 9.5490211325056]], rtol=1e-9)
    T = np.array(out["T"])
    np.testing.assert_allclose(np.linalg.pinv(T) @ np.array(out["G"]), out["K"], atol=1e-12)


def test_human_report_and_errors(tmp_path, capsys):
    p = run_inproc(capsys, ROOT / "linear_check/examples/double_integrator.json")
    assert p.returncode == 0 and "ALL CHECKS PASSED" in p.stdout and "[PASS]" in p.stdout
    p = run_inproc(capsys, ROOT / "linear_check/examples/vdp_heuristic_bessel.json")
    assert p.returncode == 1 and "FAILED: " in p.stdout and "psi_equals_K_opt" in p.stdout
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"A": [[1.0, 0.0], [0.0, -1.0]], "C": [[0.0, 1.0]],
                               "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]]}))
    p = run(bad)
    assert p.returncode == 2 and "NotDetectableError" in p.stderr
    bad.write_text(json.dumps({"A": [[1.0]], "C": [[1.0]]}))
    p = run_inproc(capsys, bad, "--json")
    assert p.returncode == 2 and "lacks the key(s) ['Q', 'R']" in p.stderr
    p = run_inproc(capsys, tmp_path / "missing.json")
    assert p.returncode == 2 and "no such SYSTEM.json" in p.stderr
    bad.write_text("{not json")
    assert run_inproc(capsys, bad).returncode == 2


def test_linearize_and_check_vdp():
    from kkl_casadi.systems import reverse_duffing, van_der_pol
    vdp = van_der_pol()
    res = lc.linearize_and_check(vdp, [0.0, 0.0], np.eye(2), 1.0)
    assert res.passed
    A0, C0 = vdp.linearize(np.zeros(2))
    np.testing.assert_allclose(A0, [[0.0, 1.0], [-1.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(res.S, lc.solve_filter_are(A0, C0, np.eye(2), 1.0).S, rtol=1e-14)
    np.testing.assert_allclose(res.K_opt, res.S @ C0.T, rtol=1e-14)
    assert res.diagnostics["f_norm"] == 0.0
    with pytest.raises(lc.NotEquilibriumError, match="not an equilibrium"):
        lc.linearize_and_check(vdp, [1.0, 0.0], np.eye(2), 1.0)
    with pytest.raises(lc.ShapeError):
        lc.linearize_and_check(vdp, [0.0], np.eye(2), 1.0)
    # reverse Duffing at 0: the linearization is not detectable (DESIGN: equilibrium_note)
    with pytest.raises(lc.NotDetectableError):
        lc.linearize_and_check(reverse_duffing(), [0.0, 0.0], np.eye(2), 1.0)
