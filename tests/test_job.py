"""The main job end to end (smoke preset): `kkl-casadi run`, `evaluate`, bad input."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from kkl_casadi.job import cli, pipeline
from kkl_casadi.errors import ConfigError

OBSERVERS = {"kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "pgain", "ekf",
             "open_loop"}


@pytest.fixture(scope="module")
def vdp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("vdp") / "run"
    rc = cli.main(["run", "vdp", "--preset", "smoke", "--seed", "3", "--out", str(out),
                   "--quiet"])
    assert rc == 0
    return out


def _numbers(block):
    """Evaluation metrics without wall-clock timings (which differ between runs)."""
    return {k: {n: {m: v for m, v in r.items() if m != "sim_seconds"} for n, r in b.items()}
            for k, b in block.items() if k in ("M", "W")}


def _is_png(path):
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000


def test_metrics_json_follows_the_schema(vdp_run):
    m = json.loads((vdp_run / "metrics.json").read_text())
    for key in ("system", "preset", "seed", "Q", "R", "versions", "stage1", "stage2",
                "evaluation"):
        assert key in m
    assert (m["system"], m["preset"], m["seed"]) == ("vdp", "smoke", 3)
    np.testing.assert_array_equal(m["Q"], np.eye(2))
    np.testing.assert_array_equal(m["R"], [[1.0]])
    for key in ("pdre_residual_mse", "lambda_min_pinv", "equilibrium", "equilibrium_are_rel_err",
                "train_seconds"):
        assert key in m["stage1"]
    assert m["stage1"]["lambda_min_pinv"] > 0
    for key in ("l_pde", "l_inv", "l_opt", "l_opt_rel", "contraction_rate", "train_seconds"):
        assert key in m["stage2"]
    assert set(m["stage2"]["variants"]) == {"kkl_opt", "kkl_opt_latent", "kkl_contract",
                                            "kkl_heuristic"}
    ev = m["evaluation"]
    assert "protocol" in ev
    for test in ("M", "W"):
        # §6.3 comparison: kkl_opt trained with R = 1e-2, and the references with that R
        assert set(ev[test]) == OBSERVERS | {"kkl_opt_R0.01", "pgain_R0.01", "ekf_R0.01"}
        for r in ev[test].values():
            assert {"rmse", "conv_time_median", "diverged"} <= set(r)
            assert isinstance(r["diverged"], int)
    # an observer that uses the measurement beats the open-loop model under measurement noise
    assert ev["M"]["ekf"]["rmse"] < ev["M"]["open_loop"]["rmse"]
    assert m["evaluation"]["contraction"]["certified_rate"] > 0


def test_figures_and_report_are_written(vdp_run):
    m = json.loads((vdp_run / "metrics.json").read_text())
    assert len(m["figures"]) >= 5
    for name in m["figures"]:
        assert _is_png(vdp_run / name), name
    assert (vdp_run / "weights_R_comparison_W.png").is_file()
    report = (vdp_run / "report.md").read_text()
    assert "kkl_opt" in report and "ekf" in report
    assert not list(vdp_run.rglob("*.tmp"))  # atomic writes leave no temporary files


def test_evaluate_reproduces_the_metrics_from_saved_models(vdp_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    before = json.loads((copy / "metrics.json").read_text())
    assert cli.main(["evaluate", str(copy), "--quiet"]) == 0
    after = json.loads((copy / "metrics.json").read_text())
    # bit-reproducible on CPU
    assert _numbers(after["evaluation"]) == _numbers(before["evaluation"])


def test_run_resumes_from_checkpoints(vdp_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    before = json.loads((copy / "metrics.json").read_text())
    (copy / "metrics.json").unlink()
    pipeline.run("vdp", preset="smoke", seed=3, out=copy, progress=False)
    m = json.loads((copy / "metrics.json").read_text())
    assert _numbers(m["evaluation"]) == _numbers(before["evaluation"])
    assert m["stage1"]["pdre_residual_mse"] == before["stage1"]["pdre_residual_mse"]


def test_user_system_module_function(tmp_path, monkeypatch):
    (tmp_path / "user_plant.py").write_text(
        "import casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
        "def damped():\n    x = ca.SX.sym('x', 2)\n"
        "    f = ca.vertcat(x[1], -x[0] - 0.5 * x[1] - 0.1 * x[0] ** 3)\n"
        "    return SymbolicSystem(x, f, x[0], domain=([-2, -2], [2, 2]), name='damped')\n"
        "def not_a_system():\n    return 'hello'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "run"
    rc = cli.main(["run", "user_plant:damped", "--preset", "smoke", "--out", str(out),
                   "--no-compare-R", "--quiet"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["system"] == "damped" and m["system_spec"] == "user_plant:damped"
    assert set(m["evaluation"]["M"]) == OBSERVERS
    # the equilibrium at 0 is detectable: stage 1 is checked against the ARE there
    assert m["stage1"]["equilibrium_are_rel_err"] is not None


def test_bad_input_gives_clear_errors(tmp_path, capsys, monkeypatch):
    assert cli.main(["run", "no_such_system", "--preset", "smoke", "--out",
                     str(tmp_path / "a")]) == 2
    assert "unknown system" in capsys.readouterr().err
    (tmp_path / "bad_mod.py").write_text("def f():\n    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert cli.main(["run", "bad_mod:f", "--preset", "smoke", "--out", str(tmp_path / "b")]) == 2
    assert "not a kkl_casadi.SymbolicSystem" in capsys.readouterr().err
    afile = tmp_path / "file.txt"
    afile.write_text("x")
    assert cli.main(["run", "vdp", "--preset", "smoke", "--out", str(afile)]) == 2
    assert "is a file" in capsys.readouterr().err
    assert afile.read_text() == "x"
    assert cli.main(["run", "vdp", "--preset", "smoke", "--R", "-1", "--out",
                     str(tmp_path / "c")]) == 2
    assert "positive definite" in capsys.readouterr().err
    assert not (tmp_path / "c" / "stage1").exists()   # nothing half-written
    assert cli.main(["evaluate", str(tmp_path / "nothing_here")]) == 2
    assert "run.json" in capsys.readouterr().err


def test_broken_or_foreign_checkpoints_are_refused(vdp_run, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(vdp_run, broken)
    (broken / "stage1" / "info_inv.pt").write_bytes(b"not a checkpoint")
    assert cli.main(["evaluate", str(broken), "--quiet"]) == 2
    assert "checkpoint" in capsys.readouterr().err
    foreign = tmp_path / "foreign"
    shutil.copytree(vdp_run, foreign)
    cfg = json.loads((foreign / "run.json").read_text())
    cfg["system"] = "duffing"
    (foreign / "run.json").write_text(json.dumps(cfg))
    assert cli.main(["evaluate", str(foreign), "--quiet"]) == 2
    assert "another model" in capsys.readouterr().err


def test_weight_matrix_checks():
    from kkl_casadi.weights import check_weights, weight_matrix
    np.testing.assert_array_equal(weight_matrix(2.0, 2, "Q", definite=False), 2 * np.eye(2))
    np.testing.assert_array_equal(weight_matrix([1, 3], 2, "Q", definite=False),
                                  np.diag([1, 3]))
    with pytest.raises(ConfigError, match="symmetric"):
        check_weights([[1, 2], [0, 1]], 1.0, 2, 1)
    with pytest.raises(ConfigError, match="semidefinite"):
        check_weights([[1, 0], [0, -1]], 1.0, 2, 1)
    with pytest.raises(ConfigError, match="positive definite"):
        check_weights(1.0, 0.0, 2, 1)
    with pytest.raises(ConfigError, match="1x1"):
        check_weights(1.0, np.eye(2), 2, 1)


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "kkl_casadi", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    for cmd in ("run", "evaluate", "train-info", "train-observer"):
        assert cmd in out.stdout
