"""The main job end to end (smoke preset): `kkl-casadi run`, `evaluate`, bad input."""

import json
import math
import shutil

import numpy as np
import pytest
import torch

from kkl_casadi import systems
from kkl_casadi.job import cli, export_run, pipeline
from kkl_casadi.errors import CheckpointError, ConfigError

OBSERVERS = {"kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "kkl_regress",
             "pgain", "ekf",
             "ukf", "ekf_ct", "open_loop"}


@pytest.fixture(scope="module")
def vdp_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("vdp") / "run"
    rc = cli.main(["run", "vdp", "--preset", "smoke", "--seed", "3", "--out", str(out),
                   "--quiet", "--jobs", "2"])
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
                                            "kkl_heuristic", "kkl_regress"}
    reg = m["stage2"]["variants"]["kkl_regress"]
    assert reg["chosen"] in range(len(reg["candidates"])) and reg["omega"] > 0
    assert "not_trained" not in m["stage2"]
    assert set(m["evaluation"]["selection"]["rmse"]) == set(m["stage2"]["variants"])
    ev = m["evaluation"]
    assert "protocol" in ev
    for test in ("M", "W", "N"):
        # §6.3 comparison: kkl_opt_latent trained with R = 1e-2, and the references with that R
        assert set(ev[test]) == OBSERVERS | {"kkl_opt_latent_R0.01", "pgain_R0.01", "ekf_R0.01"}
        for r in ev[test].values():
            assert {"rmse", "conv_time_median", "diverged"} <= set(r)
            assert isinstance(r["diverged"], int)
    # an observer that uses the measurement beats the open-loop model under measurement noise
    assert ev["M"]["ekf"]["rmse"] < ev["M"]["open_loop"]["rmse"]
    assert m["evaluation"]["contraction"]["certified_rate"] > 0
    w = m["wall_seconds"]  # the CLI's --jobs reached the run
    assert w["jobs"] == 2 and 0 < w["training"] < m["total_seconds"]


def test_figures_and_report_are_written(vdp_run):
    m = json.loads((vdp_run / "metrics.json").read_text())
    assert len(m["figures"]) >= 5
    for name in m["figures"]:
        assert _is_png(vdp_run / name), name
    assert (vdp_run / "weights_R_comparison_W.png").is_file()
    report = (vdp_run / "report.md").read_text()
    lines = report.splitlines()
    assert lines[0].startswith("# kkl-casadi run: vdp (smoke preset")
    assert "untrained" in lines[2] and "mean nothing" in lines[2]      # the smoke banner
    for test in ("M", "W"):
        for name in m["evaluation"][test]:
            assert f"- `{name}` (" in report, name                  # every observer explained
    spec = m["evaluation"]["protocol"]["tests"]
    assert f"σ_v = {spec['M']['sigma_v']:g}" in report
    assert f"σ_w = {spec['W']['sigma_w']:g}" in report
    for name in m["figures"] + ["run.json", "metrics.json", "stage1/info_inv.pt"]:
        assert f"`{name}`" in report, name                              # every file explained
    assert not list(vdp_run.rglob("*.tmp"))  # atomic writes leave no temporary files


def test_evaluate_reproduces_the_metrics_from_saved_models(vdp_run, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    before = json.loads((copy / "metrics.json").read_text())
    assert cli.main(["evaluate", str(copy), "--quiet"]) == 0
    after = json.loads((copy / "metrics.json").read_text())
    # bit-reproducible on CPU
    assert _numbers(after["evaluation"]) == _numbers(before["evaluation"])


def test_compiled_rollouts_give_the_numbers_of_the_torch_rollouts(vdp_run, tmp_path):
    """The run's evaluation (compiled KKL observers, ekf, ukf, ekf_ct) against ``engine="torch"``
    on the same saved models: the same metrics to float64 rounding, and each observer's
    engine recorded."""
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    auto = json.loads((copy / "metrics.json").read_text())["evaluation"]
    torch_ev = pipeline.evaluate(copy, progress=False, engine="torch")["evaluation"]
    compiled = {n for n, e in auto["protocol"]["engine"].items() if e == "casadi"}
    assert {"kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "ekf", "ukf",
            "ekf_ct"} <= compiled
    assert not compiled & {"pgain", "open_loop"}
    assert set(torch_ev["protocol"]["engine"].values()) == {"torch"}
    for test in ("M", "W", "N"):
        for name, r in auto[test].items():
            assert r["rmse"] == pytest.approx(torch_ev[test][name]["rmse"], rel=1e-9), name
            assert r["diverged"] == torch_ev[test][name]["diverged"]
    assert auto["selection"]["chosen"] == torch_ev["selection"]["chosen"]
    assert auto["contraction"]["observed_rate_median"] == pytest.approx(
        torch_ev["contraction"]["observed_rate_median"], rel=1e-6)
    with pytest.raises(ConfigError, match="engine must be one of"):
        pipeline.evaluate(copy, engine="numba")


def test_a_run_directory_of_version_0_1_still_evaluates_and_exports(vdp_run, tmp_path):
    """A run written before 0.2.0 names its stage-2 files with the short variant spelling
    (``observer_opt.pt``) and records it in the checkpoints: it evaluates to the same numbers
    and exports the same functions."""
    from kkl_casadi import storage
    from kkl_casadi.options import LEGACY_VARIANTS
    old = tmp_path / "old"
    shutil.copytree(vdp_run, old)
    short = {v: k for k, v in LEGACY_VARIANTS.items()}
    renamed = 0
    for stage2 in (old / "stage2", old / "compare_R" / "stage2"):
        for variant, legacy in short.items():
            ckpt = stage2 / f"observer_{variant}.pt"
            if not ckpt.is_file():
                continue
            meta, state = storage.load_checkpoint(ckpt, "kkl_observer")
            meta = dict(meta, variant=legacy)
            storage.save_checkpoint(stage2 / f"observer_{legacy}.pt", "kkl_observer", meta, state)
            ckpt.unlink()
            (stage2 / f"stage2_{variant}.json").rename(stage2 / f"stage2_{legacy}.json")
            renamed += 1
    # ... and no kkl_regress (fitted by runs since): evaluated without it, with a warning
    for f in ("observer_kkl_regress.pt", "stage2_kkl_regress.json"):
        (old / "stage2" / f).unlink()
    assert renamed == 5 and not list(old.glob("**/observer_kkl_*.pt"))
    before = json.loads((old / "metrics.json").read_text())
    assert cli.main(["evaluate", str(old), "--quiet"]) == 0
    after = json.loads((old / "metrics.json").read_text())
    drop = {"kkl_regress"}
    assert _numbers(after["evaluation"]) == {
        t: {n: r for n, r in b.items() if n not in drop}
        for t, b in _numbers(before["evaluation"]).items()}
    new, legacy = (export_run(vdp_run, variant="kkl_opt_latent", out=tmp_path / "new_export"),
                   export_run(old, variant="kkl_opt_latent", out=tmp_path / "old_export"))
    for f in ("tau.casadi", "step.casadi", "info_inv.casadi"):
        assert (tmp_path / "new_export" / f).read_bytes() == (tmp_path / "old_export" / f
                                                              ).read_bytes()
    assert legacy["variant"] == new["variant"] == "kkl_opt_latent"


def test_run_resumes_from_checkpoints(vdp_run, tmp_path, monkeypatch):
    # a rerun into a finished run directory trains nothing: it reloads every checkpoint and
    # evaluates those models (that the evaluation of saved models gives the saved numbers is
    # test_evaluate_reproduces_the_metrics_from_saved_models; here it is replaced by a probe)
    from kkl_casadi.kkl import load_observer
    from kkl_casadi.riccati import load_info_inv
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    before = json.loads((copy / "metrics.json").read_text())
    (copy / "metrics.json").unlink()
    seen = {}

    def probe(system, spec, preset, seed, Qm, Rm, info, kkl, s1, s2, extra, *args, **kw):
        seen.update(info=info, kkl=kkl, s1=s1, s2=s2, extra=extra)
        return {}

    monkeypatch.setattr(pipeline, "_evaluate", probe)
    pipeline.run("vdp", preset="smoke", seed=3, out=copy, progress=False)
    # each training's record is the one of the first run (a retraining writes its own clock)
    assert json.loads(json.dumps(seen["s1"])) == before["stage1"]
    assert json.loads(json.dumps(seen["s2"])) == before["stage2"]["variants"]
    vdp = systems.van_der_pol()
    pairs = [(seen["info"], load_info_inv(vdp_run / "stage1")),
             (seen["extra"]["info"], load_info_inv(vdp_run / "compare_R" / "stage1"))]
    for name in pipeline.VARIANTS:
        ref = load_observer(vdp_run / "stage2" / f"observer_{name}.pt", vdp)
        pairs.append((seen["kkl"][name].model, ref.model))
    ref = load_observer(vdp_run / "stage2" / "observer_kkl_regress.pt", vdp)
    pairs += [(seen["kkl"]["kkl_regress"].T, ref.T), (seen["kkl"]["kkl_regress"].tau, ref.tau)]
    ref = load_observer(vdp_run / "compare_R" / "stage2" / "observer_kkl_opt_latent.pt", vdp)
    pairs.append((seen["extra"]["observers"]["kkl_opt_latent"].model, ref.model))
    for mine, ref in pairs:
        a, b = mine.state_dict(), ref.state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_parallel_trainings_give_the_serial_numbers(vdp_run, tmp_path):
    # vdp_run trained in two worker processes (--jobs 2); the same trainings in this process
    # give the same weights bit for bit: every training runs on pipeline.TRAIN_THREADS
    # threads, in the workers and here alike
    from kkl_casadi.device import torch_threads
    from kkl_casadi.kkl import load_observer, train_observer
    from kkl_casadi.riccati import load_info_inv, train_info_inv
    vdp = systems.van_der_pol()
    with torch_threads(pipeline.TRAIN_THREADS):
        info, _ = train_info_inv(vdp, 1.0, 1.0, preset="smoke", seed=3, out=tmp_path / "s1",
                             progress=False)
        obs, _ = train_observer(vdp, info, 1.0, 1.0, variant="kkl_opt_latent", preset="smoke",
                                seed=3, progress=False)
    ref_info = load_info_inv(vdp_run / "stage1")
    ref_obs = load_observer(vdp_run / "stage2" / "observer_kkl_opt_latent.pt", vdp)
    for mine, ref in ((info, ref_info), (obs.model, ref_obs.model)):
        a, b = mine.state_dict(), ref.state_dict()
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)
    # the comparison-weight branch was trained by the workers too
    assert (vdp_run / "compare_R" / "stage2" / "observer_kkl_opt_latent.pt").is_file()
    # kkl_regress (a task without stage 1) too, as this process fits it
    from kkl_casadi.kkl import train_regression_kkl
    with torch_threads(pipeline.TRAIN_THREADS):
        reg, _ = train_regression_kkl(vdp, preset="smoke", seed=3, progress=False,
                                      evaluation=pipeline.regress_evaluation("smoke"))
    ref_reg = load_observer(vdp_run / "stage2" / "observer_kkl_regress.pt", vdp)
    np.testing.assert_array_equal(reg.eigenvalues, ref_reg.eigenvalues)
    for mine, ref in ((reg.T, ref_reg.T), (reg.tau, ref_reg.tau)):
        a, b = mine.state_dict(), ref.state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_failing_worker_is_one_line_and_stops_the_run(tmp_path, monkeypatch, capfd, caplog):
    # f is not finite on part of the domain: stage 1 refuses it inside a worker process
    import concurrent.futures.process as cfp
    import logging

    from kkl_casadi.errors import DataError
    (tmp_path / "singular_plant.py").write_text(
        "import logging\nimport casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
        "def p():\n    logging.getLogger('singular_plant').info('building the plant')\n"
        "    x = ca.SX.sym('x', 2)\n"
        "    f = ca.vertcat(x[1], -x[0] + 1e-3 * ca.log(x[0] + 1.5))\n"
        "    return SymbolicSystem(x, f, x[0], domain=([-2, -2], [2, 2]))\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with caplog.at_level(logging.INFO), \
            pytest.raises(DataError, match="not finite on the training samples") as info:
        pipeline.run("singular_plant:p", preset="smoke", jobs=2, out=tmp_path / "api",
                     progress=False)
    assert isinstance(info.value.__cause__, cfp._RemoteTraceback)  # raised in a worker
    # the workers' log records reach this process's loggers, labelled with their task
    worker = [r.getMessage() for r in caplog.records if r.processName != "MainProcess"]
    # whichever of the two stage-1 trainings fails first stops the run: R's or compare_R's
    labels = ("[R stage1] ", "[compare_R stage1] ")
    assert any(m in (lab + "building the plant" for lab in labels) for m in worker)
    assert all(m.startswith(labels) for m in worker)
    capfd.readouterr()
    out = tmp_path / "run"
    assert cli.main(["run", "singular_plant:p", "--preset", "smoke", "--jobs", "2", "--out",
                     str(out), "--quiet"]) == 2
    err = capfd.readouterr().err.strip().splitlines()   # the workers' stderr included
    assert len(err) == 1 and "f(x) is not finite on the training samples" in err[0]
    assert not (out / "stage2").exists()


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
    assert cli.main(["run", "vdp", "--preset", "smoke", "--jobs", "0", "--out",
                     str(tmp_path / "j")]) == 2
    assert "jobs must be a positive integer" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="module:function"):
        pipeline.run(systems.van_der_pol(), preset="smoke", jobs=2, out=tmp_path / "k")
    assert not (tmp_path / "j").exists() and not (tmp_path / "k").exists()
    assert cli.main(["evaluate", str(tmp_path / "nothing_here")]) == 2
    assert "run.json" in capsys.readouterr().err
    # an output that ignores the state, and a state that never reaches the output, are
    # refused before anything is written
    (tmp_path / "blind.py").write_text(
        "import casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
        "def const():\n    x = ca.SX.sym('x', 2)\n"
        "    return SymbolicSystem(x, ca.vertcat(x[1], -x[0]), ca.SX(0.5), "
        "domain=([-1, -1], [1, 1]))\n"
        "def hidden():\n    x = ca.SX.sym('x', 2)\n"
        "    return SymbolicSystem(x, -x, x[1], domain=([-1, -1], [1, 1]))\n")
    for fn, text in (("const", "does not depend on the state"), ("hidden", "not observable")):
        assert cli.main(["run", f"blind:{fn}", "--preset", "smoke", "--out",
                         str(tmp_path / fn)]) == 2
        err = capsys.readouterr().err
        assert text in err and len(err.strip().splitlines()) == 1
        assert not (tmp_path / fn).exists()


def test_report_shows_weak_observability_warnings():
    from kkl_casadi.evaluation.report import write_report
    m = _synthetic_metrics("quick")
    assert "## Warnings" not in write_report(m)
    m["observability"] = systems.lorenz().check_observability().to_dict()
    report = write_report(m)
    assert "## Warnings" in report and "badly conditioned" in report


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


# --------------------------------------------------------------------------- report.md
def _synthetic_metrics(preset):
    """A metrics dict shaped like pipeline.run's, with a protocol unlike the standard one (so a
    report that hard-codes the standard numbers fails) and no training behind it."""
    def row(rmse, conv, diverged, converged, rmse_finite=None):
        return {"rmse": rmse, "rmse_ci": [0.9 * rmse, 1.1 * rmse] if math.isfinite(rmse)
                else [math.inf, math.inf], "conv_time_median": conv, "diverged": diverged,
                "rmse_finite": rmse_finite if rmse_finite is not None else rmse,
                "converged": converged, "n_traj": 7}
    block = {"kkl_opt": row(0.21, 4.5, 0, 7), "kkl_heuristic": row(0.33, math.inf, 0, 2),
             "pgain": row(0.19, 3.25, 0, 7), "ekf": row(0.18, 2.0, 0, 7),
             "open_loop": row(math.inf, math.inf, 3, 0, rmse_finite=0.875),
             "kkl_opt_R0.01": row(0.25, 5.0, 0, 6), "my_filter": row(0.5, 1.0, 0, 7)}
    protocol = {"dt": 0.02, "horizon": 20.0, "n_traj": 7, "seed": 4, "t_window": [10.0, 20.0],
                "conv_threshold": 0.3, "div_bound": 50.0,
                "bootstrap": {"n_boot": 200, "level": 0.9}, "integrator": "RK4 (test)",
                "x0": "uniform in a test box",
                "tests": {"M": {"name": "M", "sigma_v": 0.7, "sigma_w": 0.0},
                          "W": {"name": "W", "sigma_v": 0.0, "sigma_w": 0.125}},
                "left_domain": {"M": 0, "W": 1}}
    s2 = {"l_pde": 0.1, "l_inv": 0.01, "l_opt": 0.2, "l_opt_rel": 0.3,
          "contraction_rate": 0.5, "train_seconds": 1.0}
    return {"system": "toy", "system_spec": "toy_mod:toy", "preset": preset, "seed": 4,
            "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]], "versions": {"kkl_casadi": "0"},
            "stage1": {"pdre_residual_mse": 1e-3, "lambda_min_pinv": 0.05,
                       "equilibrium_are_rel_err": None,
                       "equilibrium_note": "not detectable at 0"},
            "stage2": dict(s2, variants={"kkl_opt": s2, "kkl_heuristic": s2}),
            "evaluation": {"protocol": protocol, "M": block, "W": dict(block)},
            "figures": ["trajectory_M.png", "error_norm_W.png", "rmse_bars.png",
                        "weights_R_comparison_W.png"]}


def _table_rows(report):
    """{(test, observer): cells} of the result tables."""
    rows, test = {}, None
    for line in report.splitlines():
        if line.startswith("### Test "):
            test = line.split()[2]
        elif line.startswith("## "):
            test = None
        elif test and line.startswith("| ") and not line.startswith("| observer"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[(test, cells[0])] = cells[1:]
    return rows


def test_report_explains_protocol_values_and_observers():
    from kkl_casadi.evaluation.report import BASELINES, SMOKE_BANNER, write_report
    m = _synthetic_metrics("quick")
    report = write_report(m)
    assert SMOKE_BANNER not in report and "untrained" not in report
    # the protocol's own numbers, not the standard ones
    for text in ("σ_v = 0.7", "σ_w = 0.125", "t ∈ [10, 20] s", "7 trajectories",
                 "|x̂ − x| < 0.3", "threshold 0.3", "|x̂| ≤ 50", "90 % CI", "200 times",
                 "dt = 0.02 s", "Test W: 1 of 7"):
        assert text in report, text
    for text in ("σ_v = 0.5", "σ_w = 0.25", "[15, 30]", "95 %", "< 0.5"):
        assert text not in report, text
    # what the special values and the interval mean
    assert "`inf` means the error never stays below the threshold" in report
    assert "non-finite" in report and "bootstrap over trajectories" in report
    assert "not the randomness of training" in report
    # every observer of the metrics is explained once, with its kind
    names = list(m["evaluation"]["M"])
    observers = report.split("## Observers")[1].split("\n## ")[0]
    for name in names:
        assert observers.count(f"- `{name}` (") == 1, name
    assert all(f"`{b}`" in observers for b in BASELINES)
    rows = _table_rows(report)
    assert set(rows) == {(t, n) for t in ("M", "W") for n in names}
    kinds = {n: rows[("M", n)][0] for n in names}
    assert kinds == {"kkl_opt": "learned", "kkl_heuristic": "learned", "pgain": "baseline",
                     "ekf": "baseline", "open_loop": "baseline", "kkl_opt_R0.01": "learned",
                     "my_filter": "other"}
    assert "R = 0.01" in observers and "not a built-in observer" in observers
    # inf RMSE shows the RMSE of the trajectories that did not diverge; inf convergence time
    assert rows[("M", "open_loop")][1] == "inf (0.875)"
    assert rows[("M", "open_loop")][5] == "3"
    assert rows[("M", "kkl_heuristic")][3:5] == ["inf", "2 of 7"]
    assert rows[("M", "pgain")][3] == "3.25"
    # the stage-1 note and every output file
    assert "not detectable at 0" in report
    for f in ("run.json", "metrics.json", "report.md", "stage1/info_inv.pt",
              "stage2/observer_kkl_opt.pt", "stage2/observer_kkl_heuristic.pt", "compare_R/",
              *m["figures"]):
        assert f"`{f}`" in report, f
    files = report.split("## Files in this run directory")[1]
    assert ": figure" not in files                  # every figure name has its description


def test_report_smoke_banner_and_json_round_trip(tmp_path):
    from kkl_casadi.evaluation.report import SMOKE_BANNER, write_report
    from kkl_casadi.storage import atomic_write_json
    m = _synthetic_metrics("smoke")
    report = write_report(m)
    lines = report.splitlines()
    assert lines[0] == "# kkl-casadi run: toy (smoke preset, seed 4)"
    assert lines[2] == SMOKE_BANNER and report.count(SMOKE_BANNER) == 1
    assert "untrained" in SMOKE_BANNER and "mean nothing" in SMOKE_BANNER
    # metrics.json stores inf as null: the report read back from it is the same
    atomic_write_json(tmp_path / "metrics.json", m)
    assert write_report(json.loads((tmp_path / "metrics.json").read_text())) == report


def test_report_refuses_metrics_without_protocol():
    from kkl_casadi.errors import DataError
    from kkl_casadi.evaluation.report import write_report
    m = _synthetic_metrics("quick")
    del m["evaluation"]["protocol"]
    with pytest.raises(DataError, match="protocol"):
        write_report(m)
    with pytest.raises(DataError):
        write_report("metrics.json")


def _tree(path):
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*"))
            if p.is_file()}


def test_refused_run_leaves_the_directory_as_it_was(vdp_run, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(vdp_run, copy)
    before = _tree(copy)
    for argv in (["run", "duffing"], ["run", "vdp", "--R", "0.01"], ["run", "vdp"],
                 ["run", "vdp", "--seed", "4"]):
        # another system / R / preset (quick) / seed than the smoke seed-3 run in `copy`
        extra = [] if "--seed" in argv else ["--seed", "3"]
        preset = [] if argv[-1] == "vdp" and len(argv) == 2 else ["--preset", "smoke"]
        rc = cli.main(argv + extra + preset + ["--out", str(copy), "--quiet"])
        assert rc == 2
        assert "choose another --out" in capsys.readouterr().err
        assert _tree(copy) == before


def test_run_takes_the_plants_default_weight(tmp_path, capsys):
    """lorenz carries R = 10⁻²: a run without --R is a run with it (the refusal of a directory
    made with R = 1 shows which R the run would record, before anything is trained)."""
    lor = systems.get_system("lorenz")
    d = tmp_path / "lor"
    d.mkdir()
    rec = {"system": "lorenz", "system_name": "lorenz", "fingerprint": lor.fingerprint,
           "preset": "smoke", "seed": 0, "Q": np.eye(3).tolist(), "R": [[1.0]]}
    (d / "run.json").write_text(json.dumps(rec))
    before = _tree(d)
    assert cli.main(["run", "lorenz", "--preset", "smoke", "--out", str(d), "--quiet"]) == 2
    assert "R = [[1.0]], not [[0.01]]" in capsys.readouterr().err
    assert _tree(d) == before
    rec["R"] = [[0.01]]
    (d / "run.json").write_text(json.dumps(rec))
    before = _tree(d)
    assert cli.main(["run", "lorenz", "--preset", "smoke", "--R", "1", "--out", str(d),
                     "--quiet"]) == 2
    assert "R = [[0.01]], not [[1.0]]" in capsys.readouterr().err
    with pytest.raises(CheckpointError, match=r"R = \[\[0.01\]\], not \[\[1.0\]\]"):
        pipeline.run("lorenz", preset="smoke", R=1.0, out=d, progress=False)
    assert _tree(d) == before


def test_every_subcommand_refuses_an_unusable_device(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present: the refusal is for machines without one")
    for argv in (["run", "vdp"], ["train-info", "vdp"], ["evaluate", str(tmp_path)],
                 ["train-observer", "vdp", "--info", str(tmp_path)]):
        out = tmp_path / "o"
        rc = cli.main(argv + ["--device", "cuda", "--quiet"]
                      + ([] if argv[0] == "evaluate" else ["--out", str(out)]))
        assert rc == 2
        assert "no CUDA device" in capsys.readouterr().err
        assert not out.exists()


def test_export_subcommand_writes_loadable_functions(vdp_run, tmp_path, capsys):
    import casadi as ca

    from kkl_casadi.kkl import load_observer

    out = tmp_path / "exp"
    assert cli.main(["export", str(vdp_run), "--variant", "kkl_opt", "--out", str(out),
                     "--quiet"]) == 0
    assert "wrote" in capsys.readouterr().out
    step = ca.Function.load(str(out / "step.casadi"))
    obs = load_observer(vdp_run / "stage2" / "observer_kkl_opt.pt")
    z0 = torch.tensor([[0.1, -0.2, 0.3, 0.05]], dtype=torch.float64)
    y = torch.tensor([[[0.7], [-0.4]]], dtype=torch.float64)      # y_0, y_1
    ref = obs.simulate_latent(y, z0.to(obs.dtype), 0.01)[0, 1].double().numpy()
    got = np.asarray(step(z0[0].numpy(), y[0, 0].numpy(), y[0, 1].numpy(), 0.01)).ravel()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    assert cli.main(["export", str(tmp_path / "nothing"), "--quiet"]) == 2


def test_export_defaults_to_the_variant_the_run_chose(vdp_run, tmp_path):
    """`kkl-casadi export RUN_DIR` without --variant exports the observer the run chose on its
    validation trajectories (metrics.json); kkl_regress exports as the others do."""
    import casadi as ca

    from kkl_casadi.kkl import load_observer
    chosen = json.loads((vdp_run / "metrics.json").read_text())["evaluation"]["selection"][
        "chosen"]
    res = export_run(vdp_run, out=tmp_path / "default")
    assert res["variant"] == chosen
    res = export_run(vdp_run, variant="kkl_regress", out=tmp_path / "reg")
    obs = load_observer(vdp_run / "stage2" / "observer_kkl_regress.pt")
    assert res["nz"] == obs.nz and res["variant"] == "kkl_regress"
    T, step, tau = (ca.Function.load(str(tmp_path / "reg" / f"{k}.casadi"))
                    for k in ("T", "step", "tau"))
    y = torch.tensor([[[0.7], [-0.4], [0.1]]], dtype=torch.float64)
    xh0 = torch.tensor([[0.2, -0.1]], dtype=torch.float64)
    ref = obs.simulate(y, xh0, 0.01)[0, -1].numpy()
    z = T(xh0[0].numpy())
    for k in (1, 2):
        z = step(z, y[0, k - 1].numpy(), y[0, k].numpy(), 0.01)
    np.testing.assert_allclose(np.asarray(tau(z)).ravel(), ref, rtol=0, atol=1e-12)


def test_train_observer_fits_kkl_regress_without_a_stage_1(tmp_path, capsys):
    out = tmp_path / "reg"
    assert cli.main(["train-observer", "vdp", "--variant", "kkl_regress", "--preset", "smoke",
                     "--out", str(out), "--quiet"]) == 0
    assert "observer_kkl_regress.pt" in capsys.readouterr().out
    assert (out / "observer_kkl_regress.pt").is_file()
    assert cli.main(["train-observer", "vdp", "--variant", "kkl_regress", "--info",
                     str(tmp_path), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "needs no stage-1 result; drop --info" in capsys.readouterr().err
    assert cli.main(["train-observer", "vdp", "--variant", "kkl_opt", "--out",
                     str(tmp_path / "x"), "--quiet"]) == 2
    assert "give --info" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert cli.main(["train-observer", "forced_vdp", "--variant", "kkl_regress", "--out",
                     str(tmp_path / "x"), "--quiet"]) == 2
    assert "known inputs" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_a_plant_that_gives_kkl_regress_nothing_to_fit_runs_without_it(tmp_path, monkeypatch):
    """A DataError of kkl_regress (an output that does not move, trajectories that leave the
    domain) leaves the run going: metrics.json and `evaluate` say why it has none."""
    import kkl_casadi.kkl as kkl_mod
    from kkl_casadi.errors import DataError

    def nothing(system, **kw):
        raise DataError("output 1 does not move along any of the trajectories")
    monkeypatch.setattr(kkl_mod, "train_regression_kkl", nothing)
    monkeypatch.setattr(pipeline, "TESTS", ("M",))
    out = tmp_path / "run"
    m = pipeline.run("vdp", preset="smoke", out=out, progress=False, compare_R=False, jobs=1)
    why = m["stage2"]["not_trained"]["kkl_regress"]
    assert "does not move" in why and "kkl_regress" not in m["evaluation"]["M"]
    assert "kkl_regress" not in m["stage2"]["variants"]
    assert "does not move" in (out / "report.md").read_text()
    m2 = pipeline.evaluate(out, progress=False)
    assert m2["stage2"]["not_trained"]["kkl_regress"] == why
