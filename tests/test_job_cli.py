"""The ``kkl-casadi`` command's contract with its user, without training anything: one-line
errors with exit status 2 (also for the user's own system code), Ctrl-C → 130 with a resume
hint, internal bugs keep their traceback, ``--help`` shows defaults, logs never glue onto
progress bars."""

import argparse
import inspect
import logging
import os
import signal
import subprocess
import sys
import time

import pytest

from kkl_casadi import errors
from kkl_casadi.errors import ConfigError, InputTypeError, KKLError, UserCodeError
from kkl_casadi.job import cli, pipeline

# the design notes outside the repository, which help texts must not cite
OUTSIDE_DOC = "DESIGN" + ".md"

USER_MODULE = '''\
import casadi as ca
from kkl_casadi import SymbolicSystem


def _gain():
    return 1 / 0


def broken():
    x = ca.SX.sym("x", 2)
    return SymbolicSystem(x, ca.vertcat(x[1], -x[0] * _gain()), x[0],
                          domain=([-1, -1], [1, 1]), name="b")


def bad_shape():
    x = ca.SX.sym("x", 2)
    return SymbolicSystem(x, x[0], x[0], domain=([-1, -1], [1, 1]), name="b")


def calls_kkl_casadi_wrongly():
    from kkl_casadi.evaluation.report import describe_observer
    return describe_observer(None)
'''


def _line_of(text, needle):
    """1-based number of the first line of ``text`` containing ``needle``."""
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    (tmp_path / "my_plants.py").write_text(USER_MODULE)
    (tmp_path / "my_broken_import.py").write_text("import casadi\n\nX = undefined_name + 1\n")
    (tmp_path / "my_bad_syntax.py").write_text("x = 1\ndef f(:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _run_cli(argv, capsys):
    rc = cli.main(argv)
    err = capsys.readouterr().err
    return rc, err


def _one_error_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("kkl-casadi: error: ")
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- error types
def test_every_error_class_is_a_kkl_error_and_type_errors_stay_type_errors():
    classes = [c for _, c in inspect.getmembers(errors, inspect.isclass)
               if c.__module__ == errors.__name__]
    assert len(classes) >= 8
    for c in classes:
        assert issubclass(c, KKLError) and issubclass(c, ValueError), c
    assert issubclass(InputTypeError, TypeError)
    try:
        raise InputTypeError("x must be a tensor")
    except TypeError as exc:     # code written against TypeError keeps working
        assert isinstance(exc, KKLError)


# --------------------------------------------------------------------------- user code
def test_user_function_that_raises_is_one_line_with_its_location(user_dir, capsys):
    rc, err = _run_cli(["run", "my_plants:broken", "--preset", "smoke", "--out", "o",
                        "--quiet"], capsys)
    assert rc == 2
    line = _one_error_line(err)
    assert "'my_plants:broken'" in line and "ZeroDivisionError: division by zero" in line
    # the innermost frame in the user's file: the `1 / 0` inside _gain, not the caller
    assert f"my_plants.py:{_line_of(USER_MODULE, '1 / 0')}" in line
    assert not (user_dir / "o" / "stage1").exists()


def test_user_module_that_fails_to_import_is_one_line_with_its_location(user_dir, capsys):
    rc, err = _run_cli(["run", "my_broken_import:f", "--preset", "smoke", "--quiet"], capsys)
    assert rc == 2
    line = _one_error_line(err)
    assert "importing module 'my_broken_import'" in line and "NameError" in line
    assert "my_broken_import.py:3" in line
    rc, err = _run_cli(["run", "my_bad_syntax:f", "--preset", "smoke", "--quiet"], capsys)
    assert rc == 2
    line = _one_error_line(err)
    assert "SyntaxError" in line and "my_bad_syntax.py:2" in line


def test_kkl_error_from_a_user_function_names_the_line(user_dir, capsys):
    rc, err = _run_cli(["train-info", "my_plants:bad_shape", "--preset", "smoke", "--quiet"],
                       capsys)
    assert rc == 2
    line = _one_error_line(err)
    assert "f must have 2 entries" in line
    assert f"my_plants.py:{_line_of(USER_MODULE, 'SymbolicSystem(x, x[0]')}" in line


def test_user_code_error_is_a_kkl_error(user_dir):
    from kkl_casadi.systems import get_system
    with pytest.raises(ZeroDivisionError) as info:
        get_system("my_plants:broken")
    err = cli.user_code_error(info.value)
    assert isinstance(err, UserCodeError) and isinstance(err, KKLError)


def test_bad_preset_and_options_are_one_line(user_dir, capsys):
    with pytest.raises(ConfigError, match=r"unknown preset 'fast'; choose from"):
        pipeline.run("vdp", preset="fast")
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "vdp", "--preset", "fast"])
    assert info.value.code == 2
    assert "invalid choice: 'fast'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "vdp", "--R", "[[1, 2]", "--preset", "smoke"])
    assert info.value.code == 2
    assert "neither a number nor a JSON matrix" in capsys.readouterr().err


# --------------------------------------------------------------------------- bugs keep tracebacks
def test_internal_bugs_propagate(user_dir, monkeypatch):
    # kkl-casadi code called by the user's function fails with a non-KKLError: our bug
    with pytest.raises(TypeError):
        cli.main(["run", "my_plants:calls_kkl_casadi_wrongly", "--preset", "smoke", "--quiet"])

    def bug(*args, **kwargs):
        raise RuntimeError("internal bug")
    monkeypatch.setattr(pipeline, "run", bug)
    with pytest.raises(RuntimeError, match="internal bug"):
        cli.main(["run", "vdp", "--preset", "smoke", "--quiet"])


def test_failing_catalogue_system_is_an_internal_bug(monkeypatch):
    from kkl_casadi.systems import catalogue

    def broken():
        raise ZeroDivisionError("in the catalogue")
    monkeypatch.setitem(catalogue.CATALOGUE, "vdp", broken)
    with pytest.raises(ZeroDivisionError):
        cli.main(["run", "vdp", "--preset", "smoke", "--quiet"])


# --------------------------------------------------------------------------- Ctrl-C
def test_keyboard_interrupt_exits_130_with_a_resume_hint(monkeypatch, capsys, tmp_path):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(pipeline, "run", interrupted)
    monkeypatch.setattr(pipeline, "evaluate", interrupted)
    rc, err = _run_cli(["run", "vdp", "--preset", "smoke", "--out", str(tmp_path / "r"),
                        "--quiet"], capsys)
    assert rc == 130
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err
    assert "same command" in lines[0] and "resume" in lines[0] and str(tmp_path / "r") in lines[0]
    rc, err = _run_cli(["evaluate", str(tmp_path / "r"), "--quiet"], capsys)
    assert rc == 130 and "same command" in err and "Traceback" not in err


def _sigint_as_in_a_terminal():
    # A shell without job control (CI, `cmd &`) starts its children with SIGINT ignored, and
    # Python then keeps it ignored. A terminal's foreground process has the default disposition,
    # which Python turns into KeyboardInterrupt: restore it for the child under test.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_sigint_during_a_real_run(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "kkl_casadi", "run", "vdp", "--preset",
                             "smoke", "--out", str(out), "--no-compare-R"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_sigint_as_in_a_terminal)
    try:
        deadline = time.monotonic() + 300
        # interrupt while stage 1 trains: its first checkpoint exists
        while not (out / "stage1" / "info_inv.pt").is_file():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert last.startswith("kkl-casadi: interrupted") and "resume" in last


def _descendants(pid: int) -> list[int]:
    kids = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            kids += [int(c) for c in fh.read().split()]
    return kids + [d for k in kids for d in _descendants(k)]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


@pytest.mark.skipif(not os.path.isfile(f"/proc/{os.getpid()}/task/{os.getpid()}/children"),
                    reason="needs Linux /proc")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_killed_run_leaves_no_worker_running(tmp_path, sig):
    # a batch scheduler's time limit sends SIGTERM: the run stops its worker processes and
    # exits 143 with the resume line; after SIGKILL the workers notice and stop themselves
    out = tmp_path / "run"
    with open(tmp_path / "err", "w") as err_f:  # a file: a lingering worker holds no pipe
        proc = subprocess.Popen([sys.executable, "-m", "kkl_casadi", "run", "vdp", "--preset",
                                 "smoke", "--out", str(out), "--jobs", "2"],
                                stdout=subprocess.DEVNULL, stderr=err_f)
    workers = []
    try:
        deadline = time.monotonic() + 300
        while not (out / "stage1" / "info_inv.pt").is_file():  # both workers are training
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        workers = _descendants(proc.pid)
        assert len(workers) >= 2
        proc.send_signal(getattr(signal, sig))
        rc = proc.wait(timeout=120)
        deadline = time.monotonic() + 30
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        left = [w for w in workers if _alive(w)]
    finally:
        for pid in [proc.pid] + workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.wait()
    assert not left, f"{len(left)} worker process(es) still running after the parent's exit"
    err = (tmp_path / "err").read_text()
    if sig == "SIGTERM":
        assert rc == 143 and "Traceback" not in err, err[-2000:]
        last = err.replace("\r", "\n").strip().splitlines()[-1]
        assert last.startswith("kkl-casadi: terminated (SIGTERM)") and "resume" in last
    assert (out / "stage1" / "info_inv.pt").is_file()  # what was written is kept


# --------------------------------------------------------------------------- help
@pytest.mark.parametrize("cmd", ["run", "evaluate", "train-info", "train-observer"])
def test_help_shows_every_default_and_no_missing_file(cmd, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main([cmd, "--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert OUTSIDE_DOC not in text and "docs/design.md" in text
    sub = next(a for a in cli.build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    parser = sub.choices[cmd]
    for action in parser._actions:
        if action.option_strings and action.default not in (None, False, "==SUPPRESS=="):
            assert f"(default: {action.default})" in text, (cmd, action.dest)
        elif action.option_strings and action.default is None and not action.required:
            assert "(default: " in (action.help or ""), (cmd, action.dest)


def test_top_level_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "kkl_casadi", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and OUTSIDE_DOC not in out.stdout
    for cmd in ("run", "evaluate", "train-info", "train-observer"):
        assert cmd in out.stdout


# --------------------------------------------------------------------------- console
def test_log_lines_do_not_glue_onto_progress_bars(monkeypatch, capsys):
    from tqdm import tqdm

    def fake_run(*args, progress=True, **kwargs):
        bar = tqdm(total=4, desc="stage", file=sys.stderr)
        bar.update(1)
        logging.getLogger("kkl_casadi.test").warning("a log record")
        bar.update(3)
        bar.close()
        return {"system": "vdp", "preset": "smoke", "evaluation": {"M": {}, "W": {}}}
    monkeypatch.setattr(pipeline, "run", fake_run)
    # the console handler logging.basicConfig installs outside pytest
    monkeypatch.setattr(logging.root, "handlers", [logging.StreamHandler(sys.stderr)])
    assert cli.main(["run", "vdp", "--preset", "smoke"]) == 0
    err = capsys.readouterr().err
    line = next(ln for ln in err.split("\n") if "a log record" in ln)
    # what a terminal shows on that line: the text after the last carriage return
    shown = line.split("\r")[-1]
    assert "stage" not in shown and "|" not in shown, repr(line)


def test_cwd_is_searched_for_user_systems(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", os.getcwd())])
    (tmp_path / "here_plant.py").write_text("def f():\n    return 1 / 0\n")

    def fake_run(system, **kwargs):
        from kkl_casadi.systems import get_system
        get_system(system)
    monkeypatch.setattr(pipeline, "run", fake_run)
    # found (then its ZeroDivisionError reported), not "cannot import"
    assert cli.main(["run", "here_plant:f", "--quiet"]) == 2


def test_interrupt_inside_an_import_is_an_interrupt(monkeypatch, capsys, tmp_path):
    # Ctrl-C while a module is being imported reaches us wrapped in another exception
    def boom(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise RuntimeError("Error calling __set_name__ on ...") from exc
    monkeypatch.setattr(pipeline, "run", boom)
    rc = cli.main(["run", "vdp", "--preset", "smoke", "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 130 and "Traceback" not in err and "interrupted" in err
