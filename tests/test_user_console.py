"""The console of ``kkl-casadi`` as a user sees it (issue 43): stdout gets the result and where
the files are, stderr a few sentences without a terminal (progress bars only on one), ``-v`` the
stages' details, ``--json`` data that parses, ``--version`` the versions; the stand-alone
trainings use the run's torch thread policy; the help of ``evaluate`` / ``export`` describes
only what they take.

One smoke run, made as a user would (a subprocess, stderr not a terminal), is shared by the
module; the rest reuses its stage 1 or needs no training."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from kkl_casadi.job import cli, pipeline

#: stderr of a smoke run without a terminal: a few sentences (it was 23 KB of bars and dicts)
MAX_STDERR_LINES = 40


def _kkl(*args, cwd=None, timeout=600):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "kkl_casadi", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """``kkl-casadi run vdp --preset smoke --out DIR --jobs 1``, stdout and stderr pipes."""
    out = tmp_path_factory.mktemp("console") / "vdp_smoke"
    res = _kkl("run", "vdp", "--preset", "smoke", "--out", out, "--jobs", "1")
    assert res.returncode == 0, res.stderr[-3000:]
    return out, res


def _no_raw_dict(text):
    return "{'" not in text and '{"' not in text


# --------------------------------------------------------------------------- a run
def test_smoke_run_without_a_terminal_writes_a_few_sentences(smoke):
    _, res = smoke
    err = res.stderr
    lines = err.splitlines()
    assert len(lines) <= MAX_STDERR_LINES, err[-3000:]
    assert len(err.encode()) < 4000, len(err.encode())
    assert "\r" not in err and "it/s" not in err   # no progress bar into a pipe
    assert _no_raw_dict(err), err
    assert "resum" not in err                      # a fresh run resumes nothing
    assert all(ln.startswith("kkl-casadi: ") for ln in lines), err
    # the start line says which preset, what it is, and where the files go
    start = lines[0]
    assert "preset smoke" in start and "untrained" in start and "vdp_smoke" in start


def test_stdout_has_the_table_and_where_the_files_are(smoke):
    out, res = smoke
    text = res.stdout
    assert "RMSE in Test M" in text and "ekf" in text
    assert f"report:  {out / 'report.md'}" in text
    assert str(out / "metrics.json") in text
    fig_line = next(ln for ln in text.splitlines() if ln.startswith("figures:"))
    assert str(out) in fig_line
    m = json.loads((out / "metrics.json").read_text())
    assert m["figures"] and all(name in " ".join(text.split()) for name in m["figures"])
    assert all((out / name).is_file() for name in m["figures"])


def test_verbose_shows_the_details(smoke, tmp_path, monkeypatch, capsys):
    out, _ = smoke
    # no handler on the root logger, as outside pytest: the command installs its own
    monkeypatch.setattr(logging.root, "handlers", [])
    argv = ["train-observer", "vdp", "--info", str(out / "stage1"), "--preset", "smoke"]
    assert cli.main(argv + ["--out", str(tmp_path / "a")]) == 0
    default = capsys.readouterr().err
    assert cli.main(argv + ["--out", str(tmp_path / "b"), "-v"]) == 0
    verbose = capsys.readouterr().err
    assert default == "", default
    details = verbose.splitlines()
    assert len(details) > len(default.splitlines())
    assert any("stage 2 kkl_opt: iteration 15 of 30, validation losses" in ln
               for ln in details), verbose
    assert _no_raw_dict(verbose), verbose
    assert "\r" not in verbose
    assert logging.root.handlers == []     # the command's handler is gone again
    # -v and --quiet together are refused like any other usage error
    with pytest.raises(SystemExit) as info:
        cli.main(argv + ["--out", str(tmp_path / "c"), "-v", "--quiet"])
    assert info.value.code == 2 and "not allowed with" in capsys.readouterr().err


# --------------------------------------------------------------------------- stand-alone
def test_stand_alone_trainings_print_a_short_summary_and_json_on_request(smoke, tmp_path,
                                                                         capsys):
    out, _ = smoke
    obs = tmp_path / "obs"
    argv = ["train-observer", "vdp", "--info", str(out / "stage1"), "--preset", "smoke",
            "--out", str(obs), "--quiet"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    assert 2 <= len(lines) <= 8, text           # not the 19 lines of JSON it was
    assert "stage 2 kkl_opt" in text and str(obs) in text
    assert "observer_kkl_opt.pt" in text and "stage2_kkl_opt.json" in text
    assert _no_raw_dict(text)
    # --json: the metrics, as stage2_kkl_opt.json has them (the finished training reloaded)
    assert cli.main(argv + ["--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    saved = json.loads((obs / "stage2_kkl_opt.json").read_text())
    assert data["variant"] == saved["variant"] == "kkl_opt"
    assert data["l_pde"] == saved["l_pde"] and data["train_seconds"] == saved["train_seconds"]


def test_train_info_prints_a_short_summary(tmp_path, capsys, monkeypatch):
    # the summary of stage 1's metrics, without training: train_info_inv is replaced
    import kkl_casadi.riccati as riccati
    metrics = {"system": "vdp", "preset": "smoke", "seed": 0, "train_seconds": 1.5,
               "epochs_run": 4, "polish_evals": 30, "pdre_residual_rel": 0.25,
               "lambda_min_pinv": 1e-3, "lambda_max_pinv": 11.0,
               "equilibrium_are_rel_err": 1e-9, "riccati_targets": {"n": 128, "valid": 22}}
    monkeypatch.setattr(riccati, "train_info_inv", lambda *a, **k: (None, metrics))
    out = tmp_path / "info"
    assert cli.main(["train-info", "vdp", "--preset", "smoke", "--out", str(out),
                     "--quiet"]) == 0
    text = capsys.readouterr().out
    assert 3 <= len(text.strip().splitlines()) <= 8, text  # not the 91 lines of JSON
    assert "stage 1" in text and "info_inv.pt" in text and str(out) in text
    assert f"kkl-casadi train-observer vdp --info {out}" in text   # the next step
    assert cli.main(["train-info", "vdp", "--preset", "smoke", "--out", str(out), "--quiet",
                     "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == metrics


@pytest.mark.parametrize("cmd", ["train-info", "train-observer"])
def test_stand_alone_trainings_use_the_runs_thread_policy(cmd, smoke, tmp_path, monkeypatch,
                                                          capsys):
    # the cause of "train-observer alone is 30-50x slower than inside run": torch's default of
    # one thread per core; now both train on pipeline.TRAIN_THREADS, as the run's workers do
    import torch

    import kkl_casadi.kkl as kkl
    import kkl_casadi.riccati as riccati
    seen = []

    def fake(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return None, {"preset": "smoke", "variant": "kkl_opt"}
    monkeypatch.setattr(riccati, "train_info_inv", fake)
    monkeypatch.setattr(kkl, "train_observer", fake)
    before = torch.get_num_threads()
    out, _ = smoke
    extra = ["--info", str(out / "stage1")] if cmd == "train-observer" else []
    assert cli.main([cmd, "vdp", "--preset", "smoke", "--out", str(tmp_path / "o"), "--quiet",
                     *extra]) == 0
    assert seen == [pipeline.TRAIN_THREADS]
    assert torch.get_num_threads() == before       # restored afterwards


# --------------------------------------------------------------------------- --json, progress
def _fake_metrics():
    ev = {t: {"kkl_opt": {"rmse": 0.5, "diverged": 0}, "ekf": {"rmse": 0.25, "diverged": 1}}
          for t in ("M", "W", "N")}
    return {"system": "vdp", "preset": "quick", "seed": 0, "evaluation": ev,
            "figures": ["trajectory_M.png", "rmse_bars.png"]}


def test_run_json_is_the_table_and_the_files(monkeypatch, capsys, tmp_path):
    monkeypatch.setattr(pipeline, "run", lambda *a, **k: _fake_metrics())
    out = tmp_path / "r"
    assert cli.main(["run", "vdp", "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["report"] == str(out / "report.md")
    assert data["figures"] == [str(out / "trajectory_M.png"), str(out / "rmse_bars.png")]
    assert data["rmse"]["W"]["ekf"] == {"rmse": 0.25, "diverged": 1}
    # without --out: the pipeline's default folder
    assert cli.main(["run", "vdp", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(Path("runs") / "vdp_quick")


@pytest.mark.parametrize("tty, quiet, bars", [(False, False, False), (True, False, True),
                                              (True, True, False)])
def test_progress_bars_only_on_a_terminal_and_not_quiet(tty, quiet, bars, monkeypatch,
                                                        capsys):
    seen = {}

    def fake_run(*args, progress=True, **kwargs):
        seen["progress"] = progress
        return _fake_metrics()
    monkeypatch.setattr(pipeline, "run", fake_run)
    monkeypatch.setattr(cli, "is_terminal", lambda stream: tty)
    assert cli.main(["run", "vdp"] + (["--quiet"] if quiet else [])) == 0
    assert seen["progress"] is bars


def test_the_start_line_says_the_preset_its_cost_and_the_smoke_hint():
    fmt = cli.ConsoleFormatter(detailed=False)

    def start(preset):
        rec = logging.LogRecord("kkl_casadi.job.pipeline", logging.INFO, __file__, 1,
                                "run %s preset=%s seed=%d -> %s",
                                ("vdp", preset, 0, f"runs/vdp_{preset}"), None)
        return fmt.format(rec)
    quick = start("quick")
    assert quick.startswith("kkl-casadi: run vdp with preset quick (the default")
    assert "10 min" in quick and "--preset smoke" in quick and "runs/vdp_quick" in quick
    assert "untrained" in start("smoke")
    warn = logging.LogRecord("kkl_casadi.x", logging.WARNING, __file__, 1, "look %s",
                             ("here",), None)
    assert fmt.format(warn) == "kkl-casadi: warning: look here"


def test_console_levels_are_restored(monkeypatch):
    monkeypatch.setattr(pipeline, "run", lambda *a, **k: _fake_metrics())
    names = ("", *cli.MILESTONE_LOGGERS)
    before = {n: logging.getLogger(n).level for n in names}
    for argv in (["run", "vdp"], ["run", "vdp", "-vv"], ["run", "vdp", "--quiet"]):
        assert cli.main(argv) == 0
        assert {n: logging.getLogger(n).level for n in names} == before


# --------------------------------------------------------------------------- --version, help
def test_version_names_the_package_and_its_dependencies():
    res = subprocess.run([sys.executable, "-c",
                          "import sys\nfrom kkl_casadi.job import cli\n"
                          "try:\n    cli.main(['--version'])\nexcept SystemExit as e:\n"
                          "    print('EXIT', e.code, 'TORCH', 'torch' in sys.modules)"],
                         capture_output=True, text=True, timeout=120)
    from kkl_casadi import __version__
    first, last = res.stdout.strip().splitlines()[0], res.stdout.strip().splitlines()[-1]
    assert first.startswith(f"kkl-casadi {__version__} (")
    for dep in ("torch", "casadi", "numpy", "scipy", "control", "python"):
        assert f"{dep} " in first, first
    assert last in ("EXIT 0 TORCH False", "EXIT None TORCH False"), res.stdout  # no torch


@pytest.mark.parametrize("cmd", ["evaluate", "export"])
def test_evaluate_and_export_help_describe_only_their_options(cmd, capsys):
    with pytest.raises(SystemExit):
        cli.main([cmd, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # they take a run folder: SYSTEM, --R, --Q, --preset and --seed come from its run.json
    for absent in ("SYSTEM is a catalogue name", "R and Q are a number", "--preset",
                   "--seed", "resume from the checkpoints"):
        assert absent not in text, (cmd, absent)
    assert "run.json" in text and "docs/design.md" in text
