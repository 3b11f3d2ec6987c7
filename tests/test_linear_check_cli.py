"""``python -m linear_check SYSTEM.json [SYSTEM.json ...] [--json]``, and linearize_and_check.

References are closed forms of the 2x2 filter AREs (derived in the helpers below) and scipy
called here, never numbers taken from the code's own output.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import linear_check as lc

ROOT = Path(__file__).resolve().parents[1]
EXDIR = ROOT / "linear_check" / "examples"
EXAMPLES = sorted(EXDIR.glob("*.json"))
CONTRACT_KEYS = {"S", "P", "K", "T", "F", "G", "checks", "passed"}
EXTRA_KEYS = {"tau", "Psi", "Sigma", "poles", "mode", "diagnostics"}
EXPECT_KEYS = {"expect", "expect_reason", "expect_failed", "as_expected"}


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


# ---- closed forms of the filter ARE  A S + S A^T - S C^T C S + I = 0  (C = [1, 0], R = 1) --
# With S = [[a, b], [b, c]] and A = [[0, 1], [a21, a22]] the three entries of the ARE read
#   (1,1)  2 b - a^2 + 1 = 0
#   (1,2)  c + a21 a + a22 b - a b = 0
#   (2,2)  2 a21 b + 2 a22 c - b^2 + 1 = 0.

def S_double_integrator():
    """a21 = a22 = 0: (2,2) gives b = 1, then a = sqrt(3), c = a b = sqrt(3)."""
    r3 = np.sqrt(3.0)
    return np.array([[r3, 1.0], [1.0, r3]])


def S_harmonic_oscillator():
    """a21 = -1, a22 = 0: (2,2) gives b^2 + 2 b - 1 = 0, b = sqrt2 - 1 (a^2 = 2b + 1 > 0);
    a = sqrt(2 sqrt2 - 1), c = a (1 + b) = sqrt2 a."""
    b = np.sqrt(2.0) - 1.0
    a = np.sqrt(2.0 * np.sqrt(2.0) - 1.0)
    return np.array([[a, b], [b, np.sqrt(2.0) * a]])


def S_vdp():
    """Van der Pol at 0, a21 = -1, a22 = 1: b = (a^2 - 1)/2, c = a - b + a b; (2,2) becomes
    (a - 1)^4 = 12, so with r = 12^(1/4): a = 1 + r, b = sqrt3 + r, c = 1 + 2 sqrt3 +
    (1 + sqrt3) r; A - K C has the characteristic polynomial s^2 + r s + sqrt3, poles
    (-1 +- j) r / 2."""
    r, r3 = 12.0 ** 0.25, np.sqrt(3.0)
    return np.array([[1.0 + r, r3 + r], [r3 + r, 1.0 + 2.0 * r3 + (1.0 + r3) * r]])


CLOSED_FORM = {"double_integrator.json": S_double_integrator,
               "harmonic_oscillator.json": S_harmonic_oscillator,
               "vdp_linearized.json": S_vdp, "vdp_linearized_nz4.json": S_vdp,
               "vdp_heuristic_bessel.json": S_vdp}


def test_closed_forms_solve_their_are():
    """The hand-derived S solve the ARE and stabilize (so they are the unique stabilizing S)."""
    for A, S in (([[0.0, 1.0], [0.0, 0.0]], S_double_integrator()),
                 ([[0.0, 1.0], [-1.0, 0.0]], S_harmonic_oscillator()),
                 ([[0.0, 1.0], [-1.0, 1.0]], S_vdp())):
        A, C = np.array(A), np.array([[1.0, 0.0]])
        np.testing.assert_allclose(A @ S + S @ A.T + np.eye(2), S @ C.T @ C @ S, rtol=0,
                                   atol=1e-13 * np.abs(S).max() ** 2)
        assert np.max(np.linalg.eigvals(A - S @ C.T @ C).real) < 0
        assert np.linalg.eigvalsh(S)[0] > 0
    r = 12.0 ** 0.25
    S = S_vdp()
    Acl = np.array([[0.0, 1.0], [-1.0, 1.0]]) - S[:, :1] @ np.array([[1.0, 0.0]])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Acl)),
                               np.sort_complex([(-1 - 1j) * r / 2, (-1 + 1j) * r / 2]),
                               rtol=1e-14)


def _check_object(out, path, S_ref):
    for key in CONTRACT_KEYS:
        assert key in out, (path.name, key)
    for c in out["checks"].values():
        assert set(c) == {"value", "tol", "passed"}
    assert out["passed"] == all(c["passed"] for c in out["checks"].values())
    np.testing.assert_allclose(out["S"], S_ref, rtol=1e-12, atol=0)
    A, C, R = (np.array(json.loads(path.read_text())[k], float) for k in ("A", "C", "R"))
    np.testing.assert_allclose(out["K"], S_ref @ C.T @ np.linalg.inv(R), rtol=1e-12)
    np.testing.assert_allclose(out["P"], np.linalg.inv(S_ref), rtol=1e-11)


def _reference_S(path):
    if path.name in CLOSED_FORM:
        return CLOSED_FORM[path.name]()
    d = json.loads(path.read_text())
    A, C, Q, R = (np.array(d[k], float) for k in ("A", "C", "Q", "R"))
    return sla.solve_continuous_are(A.T, C.T, Q, R)


def test_examples_describe_themselves():
    names = {p.name for p in EXAMPLES}
    assert {"harmonic_oscillator.json", "double_integrator.json", "vdp_linearized.json",
            "two_mass_4state.json", "vdp_heuristic_bessel.json"} <= names
    for path in EXAMPLES:
        sf = lc.read_system(path)
        assert sf.name and sf.description, path.name
        if sf.expect == "fail":
            assert sf.expect_reason and sf.expect_failed, path.name
    assert lc.read_system(EXDIR / "vdp_heuristic_bessel.json").expect == "fail"


def test_single_file_json_contract(capsys):
    """One file: exactly the object of ``LinearCheckResult.to_dict`` (plus the expect keys
    for a file that declares ``expect``); exit 0 iff every check passed for plain files."""
    for path in EXAMPLES:
        p = run_inproc(capsys, path, "--json")
        out = json.loads(p.stdout)
        assert isinstance(out, dict)
        _check_object(out, path, _reference_S(path))
        sf = lc.read_system(path)
        extra = EXPECT_KEYS if sf.declares_expect else set()
        assert set(out) == CONTRACT_KEYS | EXTRA_KEYS | extra, path.name
        if sf.expect == "pass":
            assert out["passed"], path.name
            assert p.returncode == 0, (path.name, p.stderr)
        else:
            assert not out["passed"] and out["as_expected"], path.name
            assert sorted(n for n, c in out["checks"].items() if not c["passed"]) \
                == sorted(sf.expect_failed)
            assert p.returncode == 0, (path.name, p.stderr)


def test_all_examples_in_one_call():
    """``python -m linear_check linear_check/examples/*.json``: the shell's expansion."""
    paths = [str(p.relative_to(ROOT)) for p in EXAMPLES]
    p = run(*paths)
    assert p.returncode == 0, p.stderr
    assert p.stderr == ""
    blocks = p.stdout.split("\nfile:        ")
    assert blocks[0].startswith("file:        ")
    blocks[0] = blocks[0][len("file:        "):]
    assert len(blocks) == len(paths)
    for path, block in zip(paths, blocks):
        sf = lc.read_system(ROOT / path)
        lines = block.splitlines()
        assert lines[0] == path
        assert lines[1] == f"name:        {sf.name}"
        assert lines[2] == f"description: {sf.description}"
        if sf.expect == "fail":
            assert lines[3].startswith("expect:      FAIL, on purpose: ")
            assert sf.expect_reason in lines[3]
            assert "FAILED AS EXPECTED" in block and "ALL CHECKS PASSED" not in block
        else:
            assert "ALL CHECKS PASSED" in block and "EXPECTED" not in block
    summary = p.stdout[p.stdout.index("\nsummary: "):].splitlines()[1:]
    assert summary[0] == (f"summary: {len(paths)} files: {len(paths) - 1} passed, "
                          "1 failed as expected; exit status 0")
    for path, line in zip(paths, summary[1:]):
        assert line.startswith("  [ok] ") and path in line
    # --json with several files: a list of the single-file objects plus "file", "as_expected"
    p = run(*paths, "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert isinstance(out, list) and [o["file"] for o in out] == paths
    for o, path in zip(out, paths):
        _check_object(o, ROOT / path, _reference_S(ROOT / path))
        assert o["as_expected"] is True
        assert o["passed"] is (lc.read_system(ROOT / path).expect == "pass")


def test_vdp_values_and_nz4(capsys):
    out = json.loads(run_inproc(capsys, EXDIR / "vdp_linearized_nz4.json", "--json").stdout)
    assert np.array(out["T"]).shape == (4, 2) and np.array(out["F"]).shape == (4, 4)
    np.testing.assert_allclose(out["S"], S_vdp(), rtol=1e-12, atol=0)
    T, F, G = (np.array(out[k]) for k in ("T", "F", "G"))
    A, C = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]])
    K = S_vdp()[:, :1]
    np.testing.assert_allclose(np.linalg.pinv(T) @ G, K, rtol=1e-12)
    np.testing.assert_allclose(F @ T, T @ A - G @ C, atol=1e-12 * np.abs(F).max())
    np.testing.assert_array_equal(T, json.loads((EXDIR / "vdp_linearized_nz4.json").read_text())
                                  ["T"])


def test_heuristic_example_against_pole_placement(capsys):
    """vdp_heuristic_bessel: Psi is fixed by sigma(A - Psi C) = sigma(F) (single output), so
    trace(F) = 1 - psi1 and det(F) = 1 - psi1 + psi2; Sigma_Psi solved here by Kronecker."""
    out = json.loads(run_inproc(capsys, EXDIR / "vdp_heuristic_bessel.json", "--json").stdout)
    r3 = np.sqrt(3.0)
    Psi = np.array([[1.0 + 2.0 * r3], [4.0 + 2.0 * r3]])  # tr F = -2 sqrt3, det F = 4
    np.testing.assert_allclose(out["Psi"], Psi, rtol=1e-12)
    A, C = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]])
    M = A - Psi @ C
    L = np.kron(np.eye(2), M) + np.kron(M, np.eye(2))
    Sig = np.linalg.solve(L, -(np.eye(2) + Psi @ Psi.T).reshape(-1)).reshape(2, 2)
    np.testing.assert_allclose(out["Sigma"], Sig, rtol=1e-12)
    np.testing.assert_allclose(out["diagnostics"]["trace_ratio_Sigma_over_S"],
                               np.trace(Sig) / np.trace(S_vdp()), rtol=1e-12)
    K = S_vdp()[:, :1]
    dpsi = np.linalg.norm(Psi - K) / max(np.linalg.norm(Psi), np.linalg.norm(K))
    np.testing.assert_allclose(out["checks"]["psi_equals_K_opt"]["value"], dpsi, rtol=1e-11)


def _variant(tmp_path, name, **changes):
    """A copy of the heuristic example with keys replaced (None deletes)."""
    d = json.loads((EXDIR / "vdp_heuristic_bessel.json").read_text())
    for k, v in changes.items():
        if v is None:
            d.pop(k, None)
        else:
            d[k] = v
    path = tmp_path / name
    path.write_text(json.dumps(d))
    return path


def test_exit_status_rule(tmp_path, capsys):
    heur = EXDIR / "vdp_heuristic_bessel.json"
    good = EXDIR / "double_integrator.json"
    # a file that fails on purpose, failing exactly as declared: status 0, said clearly
    p = run_inproc(capsys, heur)
    assert p.returncode == 0
    assert "expect:      FAIL, on purpose: " in p.stdout
    assert "FAILED: psi_equals_K_opt" in p.stdout and "FAILED AS EXPECTED" in p.stdout
    # the same observer in a user file without "expect": 0 iff every check passed -> 1
    plain = _variant(tmp_path, "plain.json", expect=None, expect_reason=None,
                     expect_failed=None)
    p = run_inproc(capsys, plain)
    assert p.returncode == 1 and "FAILED: " in p.stdout and "EXPECTED" not in p.stdout
    p = run_inproc(capsys, plain, "--json")
    out = json.loads(p.stdout)
    assert p.returncode == 1 and out["passed"] is False
    assert set(out) == CONTRACT_KEYS | EXTRA_KEYS
    # failing other checks than declared: 1
    other = _variant(tmp_path, "other.json", expect_failed=["psi_equals_K_opt"])
    p = run_inproc(capsys, other)
    assert p.returncode == 1 and "FAILED DIFFERENTLY THAN EXPECTED" in p.stdout
    # "expect": "fail" without expect_failed: any failure is as expected
    anyfail = _variant(tmp_path, "anyfail.json", expect_failed=None)
    assert run_inproc(capsys, anyfail).returncode == 0
    # expected to fail but passing: 1
    d = json.loads(good.read_text())
    d.update(expect="fail", expect_reason="a test of the unexpected pass")
    unexpected_pass = tmp_path / "unexpected_pass.json"
    unexpected_pass.write_text(json.dumps(d))
    p = run_inproc(capsys, unexpected_pass, "--json")
    out = json.loads(p.stdout)
    assert p.returncode == 1 and out["passed"] is True and out["as_expected"] is False
    assert out["expect"] == "fail" and out["expect_reason"] == "a test of the unexpected pass"
    # several files: 0 only when all meet their expectation
    assert run_inproc(capsys, good, heur).returncode == 0
    p = run_inproc(capsys, good, plain, heur)
    assert p.returncode == 1
    assert f"[NOT OK] {plain}" in p.stdout
    assert "summary: 3 files: 1 passed, 1 failed as expected, 1 failed; exit status 1" \
        in p.stdout
    # an unreadable file: 2, the other files still checked and reported
    missing = tmp_path / "missing.json"
    p = run_inproc(capsys, good, missing, plain)
    assert p.returncode == 2
    assert "no such SYSTEM.json file" in p.stderr and str(missing) in p.stderr
    assert "ALL CHECKS PASSED" in p.stdout and "FAILED: " in p.stdout
    assert "error (SystemFileError)" in p.stdout
    p = run_inproc(capsys, good, missing, "--json")
    out = json.loads(p.stdout)
    assert p.returncode == 2 and [o["file"] for o in out] == [str(good), str(missing)]
    assert out[0]["as_expected"] is True and out[0]["passed"] is True
    assert out[1]["error"]["type"] == "SystemFileError" and out[1]["passed"] is False
    assert out[1]["as_expected"] is False


def test_help_shows_defaults_and_exit_status(capsys):
    from linear_check.__main__ import main
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps to the terminal width
    assert "SYSTEM.json [SYSTEM.json ...]" in text
    assert "(default: off)" in text
    assert "(default: each file's 'seed' key, else 0)" in text
    assert "exit status: 0 every file met its expectation" in text
    assert '"expect": "fail"' in text
    assert "DESIGN" not in text
    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 2


def test_seed_option(capsys):
    """--seed overrides the file's seed: another random T, the same S."""
    path = EXDIR / "vdp_linearized.json"
    a = json.loads(run_inproc(capsys, path, "--json").stdout)
    b = json.loads(run_inproc(capsys, path, "--json", "--seed", "5").stdout)
    c = json.loads(run_inproc(capsys, path, "--json", "--seed", "0").stdout)
    assert a["T"] == c["T"] and a["T"] != b["T"]
    np.testing.assert_allclose(b["S"], S_vdp(), rtol=1e-12)
    assert b["passed"]


def test_errors(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"A": [[1.0, 0.0], [0.0, -1.0]], "C": [[0.0, 1.0]],
                               "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]]}))
    p = run(bad)
    assert p.returncode == 2 and "NotDetectableError" in p.stderr and p.stdout == ""
    assert p.stderr.count("\n") == 1 and str(bad) in p.stderr
    bad.write_text(json.dumps({"A": [[1.0]], "C": [[1.0]]}))
    p = run_inproc(capsys, bad, "--json")
    assert p.returncode == 2 and "lacks the key(s) ['Q', 'R']" in p.stderr and p.stdout == ""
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
    # f = (x2, mu (1 - x1^2) x2 - x1), h = x1 with mu = 1: the Jacobians at 0 by hand
    np.testing.assert_allclose(A0, [[0.0, 1.0], [-1.0, 1.0]], atol=1e-14)
    np.testing.assert_allclose(C0, [[1.0, 0.0]], atol=1e-14)
    np.testing.assert_allclose(res.S, S_vdp(), rtol=1e-12)
    np.testing.assert_allclose(res.K_opt, S_vdp()[:, :1], rtol=1e-12)
    assert res.diagnostics["f_norm"] == 0.0
    with pytest.raises(lc.NotEquilibriumError, match="not an equilibrium"):
        lc.linearize_and_check(vdp, [1.0, 0.0], np.eye(2), 1.0)
    with pytest.raises(lc.ShapeError):
        lc.linearize_and_check(vdp, [0.0], np.eye(2), 1.0)
    # reverse Duffing at 0: the marginal mode of the linearization is unseen (not detectable)
    with pytest.raises(lc.NotDetectableError):
        lc.linearize_and_check(reverse_duffing(), [0.0, 0.0], np.eye(2), 1.0)
