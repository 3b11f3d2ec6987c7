"""Issue 43, refusals before writes: the user's commands (``kkl-casadi ...`` as
``cli.main([...])``, in a fresh working directory so that the default ``runs/`` folder is
there), each refused one with exit status 2, one line on stderr naming both sides, and the
folder byte for byte as it was (every file's path, size, hash and mtime, and every folder).

One smoke run (what ``kkl-casadi run vdp --preset smoke`` trains, in its default folder
runs/vdp_smoke; its evaluation, which no refusal reads, is skipped to keep the file short) is
made once; each test works on a copy of it.
"""

import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import pytest
import torch

from kkl_casadi import storage
from kkl_casadi.errors import DataError
from kkl_casadi.job import cli, pipeline

RUN = Path("runs") / "vdp_smoke"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """The folder of ``kkl-casadi run vdp --preset smoke`` (seed 0, R = 1, the comparison
    with R = 0.01), made in the default place runs/vdp_smoke."""
    root = tmp_path_factory.mktemp("user")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        mp.setattr(pipeline, "_evaluate", lambda *args, **kwargs: {})
        pipeline.run("vdp", preset="smoke", jobs=2, progress=False)
    assert (root / RUN / "compare_R" / "stage2" / "observer_kkl_opt_latent.pt").is_file()
    return root / RUN


@pytest.fixture
def work(base, tmp_path, monkeypatch):
    """A working directory holding a copy of the run in runs/vdp_smoke."""
    monkeypatch.chdir(tmp_path)
    shutil.copytree(base, tmp_path / RUN)
    return tmp_path


def snapshot(root):
    """Every file under ``root`` (path, size, bytes hash, mtime_ns) and every folder."""
    root = Path(root)
    files, dirs = {}, set()
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_dir():
            dirs.add(rel)
        else:
            st = p.stat()
            files[rel] = (st.st_size, hashlib.sha256(p.read_bytes()).hexdigest(),
                          st.st_mtime_ns)
    return files, dirs


def refused(capsys, argv, *expected):
    """Run ``kkl-casadi argv`` in the current directory: exit 2, one error line holding each
    of ``expected``, nothing on disk changed; returns the line."""
    before = snapshot(".")
    rc = cli.main(argv + ["--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("kkl-casadi: error: "), err
    assert "Traceback" not in err
    for text in expected:
        assert text in lines[0], lines[0]
    assert snapshot(".") == before, argv
    return lines[0]


# ------------------------------------------------------------------ reruns into a run folder
def test_rerun_with_another_R_into_the_default_folder_is_refused_at_once(work, capsys):
    # the issue: overwrote run.json, started the workers, failed 18 s later
    refused(capsys, ["run", "vdp", "--preset", "smoke", "--R", "0.5"],
            "runs/vdp_smoke holds a run made for R = [[1.0]], not [[0.5]] (--R)",
            "rerun with --R 1 to resume it", "choose another --out or delete that directory")


def test_rerun_with_another_seed_into_the_default_folder_is_refused(work, capsys):
    refused(capsys, ["run", "vdp", "--preset", "smoke", "--seed", "1"],
            "runs/vdp_smoke holds a run made for seed = 0, not 1 (--seed)",
            "rerun with --seed 0 to resume it")


@pytest.mark.parametrize("argv, expected", [
    (["--no-compare-R"], "made for the weight comparison (compare_R/), not --no-compare-R; "
                         "rerun without --no-compare-R"),
    (["--Q", "2"], "Q = [[1.0, 0.0], [0.0, 1.0]], not [[2.0, 0.0], [0.0, 2.0]] (--Q)"),
    (["--seed", "2", "--R", "0.1"], "made for seed = 0 and R = [[1.0]], not seed = 2 and "
                                    "R = [[0.1]] (--seed, --R); rerun with --seed 0 --R 1"),
    (["--preset", "quick", "--out", str(RUN)], "made for preset = smoke, not quick "
                                                "(--preset)"),
])
def test_every_other_option_is_refused_naming_both_sides(work, capsys, argv, expected):
    preset = [] if "--preset" in argv else ["--preset", "smoke"]
    refused(capsys, ["run", "vdp"] + preset + argv, "runs/vdp_smoke holds a run ", expected)


def test_another_system_into_a_run_folder_is_refused(work, capsys):
    refused(capsys, ["run", "duffing", "--preset", "smoke", "--out", str(RUN)],
            "made for system = vdp, not duffing (SYSTEM)")


def test_another_input_signal_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    plan = pipeline.check_run("forced_vdp", preset="smoke", test_input="constant:0",
                              out="fv")
    storage.atomic_write_json(Path("fv") / "run.json", plan.record)
    # a checkpoint behind it (its metadata is all the check reads)
    storage.save_checkpoint(Path("fv") / "stage1" / "info_inv.pt", "info_inv",
                            {"fingerprint": plan.system.fingerprint, "system": "forced_vdp",
                             "Q": plan.Q.tolist(), "R": plan.R.tolist(), "seed": 0,
                             "preset": {"name": "smoke"}}, {})
    refused(capsys, ["run", "forced_vdp", "--preset", "smoke", "--out", "fv"],
            "fv holds a run made for input = constant:0, not multisine:", "(--input)",
            "rerun with --input constant:0")


def test_a_failed_run_leaves_no_run_json_to_block_the_fixed_rerun(tmp_path, monkeypatch,
                                                                  capsys):
    """The issue: a run that failed before training left a run.json, and the rerun after the
    system was fixed in the same module was refused with "holds a run made for system =
    singular, not singular".  Now the failed run takes its run.json (and folder) back; one
    left by a killed run is refused naming both models and how to start afresh."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    plant = tmp_path / "plant.py"

    def write_plant(f1):
        plant.write_text(
            "import casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
            "def f():\n    x = ca.SX.sym('x', 2)\n"
            f"    return SymbolicSystem(x, ca.vertcat(x[1], {f1}), x[0],\n"
            "                          domain=([-1, -1], [1, 1]), name='singular')\n")
        monkeypatch.delitem(sys.modules, "plant", raising=False)

    argv = ["run", "plant:f", "--preset", "smoke", "--jobs", "1"]
    # f singular in its domain: stage 1 refuses it after run.json, before any checkpoint
    write_plant("-x[0] / (x[0]**2 + x[1]**2)")
    refused(capsys, argv, "f(x) is not finite")
    folder = Path("runs") / "singular_smoke"
    assert not Path("runs").exists()
    leftover = pipeline.check_run("plant:f", preset="smoke").record  # as a killed run left it
    write_plant("-x[0] - x[0]**3")      # fixed in the same module: another fingerprint
    storage.atomic_write_json(folder / "run.json", leftover)
    refused(capsys, argv, "runs/singular_smoke holds a run made for another model of singular "
                          f"(fingerprint {leftover['fingerprint']}, not ",
            "it holds no checkpoint (that run stopped before training): delete "
            "runs/singular_smoke/run.json to start afresh")
    (folder / "run.json").unlink()
    before = snapshot(".")

    def stop(*args, **kwargs):  # the fixed rerun got past every check: stop it there
        raise DataError("stopped after the checks")

    monkeypatch.setattr(pipeline, "_train_all", stop)
    assert cli.main(argv + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert "holds a run" not in err and "stopped after the checks" in err
    assert snapshot(".") == before      # its run.json taken back: the folder as it was


# ------------------------------------------------------------- paths that are no folder
def _stage_args(kind):
    return {"run": ["run", "vdp", "--preset", "smoke"],
            "sweep": ["run", "vdp", "--preset", "smoke", "--seeds", "0", "1"],
            "train-info": ["train-info", "vdp", "--preset", "smoke"],
            "train-observer": ["train-observer", "vdp", "--preset", "smoke", "--info",
                               str(RUN / "stage1")],
            "export": ["export", str(RUN)]}[kind]


@pytest.mark.parametrize("kind", ["run", "sweep", "train-info", "train-observer", "export"])
def test_out_under_a_file_or_in_proc_is_one_line(work, capsys, kind):
    Path("notes.txt").write_text("x")
    refused(capsys, _stage_args(kind) + ["--out", "notes.txt/sub"], "notes.txt/sub")
    if Path("/proc/self").is_dir():
        refused(capsys, _stage_args(kind) + ["--out", "/proc/x"], "/proc/x")
    refused(capsys, _stage_args(kind) + ["--out", "notes.txt"], "notes.txt")


def test_evaluate_of_a_path_under_a_file_is_one_line(work, capsys):
    Path("notes.txt").write_text("x")
    refused(capsys, ["evaluate", "notes.txt/sub"], "notes.txt/sub holds no run.json")


# ------------------------------------------------------- a folder that mixes two runs
def test_evaluate_and_export_refuse_a_folder_that_mixes_two_runs(work, capsys):
    # the state the R = 0.5 rerun left: run.json R = 0.5 over the R = 1 models
    cfg = json.loads((RUN / "run.json").read_text())
    storage.atomic_write_json(RUN / "run.json", dict(cfg, R=[[0.5]]))
    both = ("runs/vdp_smoke mixes two runs: stage1/info_inv.pt was trained with R = [[1.0]], "
            "but its run.json records R = [[0.5]]")
    refused(capsys, ["evaluate", str(RUN)], both,
            "`kkl-casadi run vdp --preset smoke --seed 0 --R 1")
    refused(capsys, ["export", str(RUN)], both)
    refused(capsys, ["export", str(RUN), "--out", "exp"], both)
    # the comparison trained with another R: its row would be labelled kkl_opt_latent_R0.01
    storage.atomic_write_json(RUN / "run.json", cfg)
    shutil.copy(RUN / "stage1" / "info_inv.pt", RUN / "compare_R" / "stage1" / "info_inv.pt")
    refused(capsys, ["evaluate", str(RUN)],
            "compare_R/stage1/info_inv.pt was trained with R = [[1.0]], but the comparison "
            "weight of its run.json's R = [[1.0]] is [[0.01]]")
    refused(capsys, ["run", "vdp", "--preset", "smoke"],
            "compare_R/stage1/info_inv.pt trained with the comparison weight R = [[1.0]], "
            "not [[0.01]]")


def test_the_command_that_made_the_checkpoints_repairs_an_overwritten_run_json(
        work, monkeypatch):
    cfg = json.loads((RUN / "run.json").read_text())
    storage.atomic_write_json(RUN / "run.json", dict(cfg, R=[[0.5]], seed=1))
    monkeypatch.setattr(pipeline, "_evaluate", lambda *a, **k: {})  # the evaluation: skipped
    pipeline.run("vdp", preset="smoke", out=RUN, progress=False)   # trains nothing: resumes
    assert json.loads((RUN / "run.json").read_text()) == cfg


def test_evaluate_of_another_model_names_both_systems(work, capsys):
    cfg = json.loads((RUN / "run.json").read_text())
    storage.atomic_write_json(RUN / "run.json", dict(cfg, system="duffing"))
    refused(capsys, ["evaluate", str(RUN)], "another model", "'vdp'", "'duffing'")


# ------------------------------------------------- the folders of the stand-alone stages
def test_train_info_refuses_a_stage1_folder_of_another_run(work, capsys):
    s1 = str(RUN / "stage1")
    refused(capsys, ["train-info", "vdp", "--preset", "smoke", "--R", "0.5", "--out", s1],
            "holds a stage-1 result (info_inv.pt) made for R = [[1.0]], not [[0.5]] (--R)")
    refused(capsys, ["train-info", "vdp", "--preset", "smoke", "--seed", "1", "--out", s1],
            "made for seed = 0, not 1 (--seed)")
    refused(capsys, ["train-info", "duffing", "--preset", "smoke", "--out", s1],
            "made for system = vdp, not duffing")
    refused(capsys, ["train-info", "vdp", "--out", s1], "made for preset = smoke, not quick")
    refused(capsys, ["train-info", "vdp", "--preset", "smoke", "--out", str(RUN)],
            "is the folder of a `kkl-casadi run`")


def test_train_observer_refuses_a_stage2_folder_of_another_run(work, capsys):
    s2 = str(RUN / "stage2")
    refused(capsys, ["train-observer", "vdp", "--preset", "smoke", "--info",
                     str(RUN / "compare_R" / "stage1"), "--R", "0.01", "--out", s2],
            "holds an observer (observer_kkl_contract.pt) made for R = [[1.0]], not [[0.01]]")
    refused(capsys, ["train-observer", "vdp", "--preset", "smoke", "--seed", "4", "--info",
                     str(RUN / "stage1"), "--out", s2], "made for seed = 0, not 4 (--seed)")
    # the same options on another stage-1 result than the one the observer was trained on
    meta, state = storage.load_checkpoint(RUN / "stage1" / "info_inv.pt", "info_inv")
    state["model"] = {k: v + 1e-3 if torch.is_floating_point(v) else v
                      for k, v in state["model"].items()}
    storage.save_checkpoint(Path("other") / "info_inv.pt", "info_inv", meta, state)
    refused(capsys, ["train-observer", "vdp", "--preset", "smoke", "--info", "other",
                     "--out", s2],
            "observer_kkl_opt.pt trained on another stage-1 result than --info other")
    # the stage-1 result it was trained on, the same options: it resumes (nothing to train)
    assert cli.main(["train-observer", "vdp", "--preset", "smoke", "--info",
                     str(RUN / "stage1"), "--out", s2, "--quiet"]) == 0
    capsys.readouterr()


def test_a_failed_train_observer_leaves_no_folder(work, capsys, monkeypatch):
    info = str(RUN / "stage1")
    # refused before the folder is made (P̂⁻¹ of R = 1, observer asked for R = 0.5)
    refused(capsys, ["train-observer", "vdp", "--preset", "smoke", "--info", info, "--R",
                     "0.5", "--out", "new/obs"], "R = [[1.0]], not [[0.5]]")
    # a training that fails before its first file: the folders it made are removed

    def fails(*args, **kwargs):
        raise DataError("the stage-2 loss became nan")

    import kkl_casadi.kkl
    monkeypatch.setattr(kkl_casadi.kkl, "train_observer", fails)
    assert cli.main(["train-observer", "vdp", "--preset", "smoke", "--info", info, "--out",
                     "new/obs", "--quiet"]) == 2
    assert "loss became nan" in capsys.readouterr().err
    assert not Path("new").exists()


def test_a_sweep_checks_every_seed_folder_before_the_first_run(work, capsys, monkeypatch):
    (Path("sw")).mkdir()
    shutil.copytree(RUN, Path("sw") / "seed_1")   # a seed-0 run where seed 1 goes
    refused(capsys, ["run", "vdp", "--preset", "smoke", "--seeds", "0", "1", "--out", "sw"],
            "sw/seed_1 holds a run made for seed = 0, not 1 (--seed)")
    assert not (Path("sw") / "seed_0").exists()
    # fresh folders pass the checks, and the sweep gets the folder they were made for
    import kkl_casadi.job.sweep
    seen = {}

    def stop(system, seeds, **kwargs):
        seen.update(kwargs, seeds=seeds)
        raise DataError("stopped after the checks")

    monkeypatch.setattr(kkl_casadi.job.sweep, "sweep", stop)
    assert cli.main(["run", "vdp", "--preset", "smoke", "--seeds", "0", "1", "--quiet"]) == 2
    assert "stopped after the checks" in capsys.readouterr().err
    assert seen["out"] == Path("runs") / "vdp_smoke_sweep" and seen["seeds"] == [0, 1]


def test_output_dir_removes_only_the_folders_it_made(tmp_path):
    kept = tmp_path / "kept"
    kept.mkdir()
    with pytest.raises(RuntimeError):
        with storage.output_dir(kept / "a" / "b"):
            (kept / "a" / "b" / "c").mkdir()
            raise RuntimeError
    assert sorted(os.listdir(tmp_path)) == ["kept"] and not os.listdir(kept)
    with pytest.raises(RuntimeError):
        with storage.output_dir(kept / "x") as out:
            (out / "f.txt").write_text("1")
            raise RuntimeError
    assert (kept / "x" / "f.txt").read_text() == "1"


def test_a_folder_made_meanwhile_by_another_process_is_taken(tmp_path, monkeypatch):
    """Two seeds of a sweep may make their common parent at the same time: the one that finds
    it made between its check and its mkdir goes on (and does not count it as its own)."""
    from kkl_casadi import storage
    parent, child = tmp_path / "sweep", tmp_path / "sweep" / "seed_0"
    real = storage._first_existing

    def raced(path):
        top, missing = real(path)
        if parent in missing and not parent.exists() and len(missing) == 2:
            raced.calls += 1
            if raced.calls == 2:  # make_output_dir's own look (the first is the check's)
                parent.mkdir()    # the other seed's process, after this one looked
        return top, missing
    raced.calls = 0
    monkeypatch.setattr(storage, "_first_existing", raced)
    made = storage.make_output_dir(child)
    assert child.is_dir() and made == [child]
