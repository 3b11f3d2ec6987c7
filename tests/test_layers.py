"""The import graph of the library (tests/import_graph.py): no cycle, no upward import, and
``import linear_check`` / ``kkl-casadi --help`` without torch."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import import_graph as ig  # noqa: E402

ROOT = ig.ROOT


@pytest.fixture(scope="module")
def graph():
    return ig.build_graph()


def test_no_cycle_between_files(graph):
    cycles = ig.file_cycles(graph)
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_no_cycle_between_folders(graph):
    cycles = ig.folder_cycles(graph)
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_no_upward_import(graph):
    up = ig.upward_imports(graph)
    assert not up, "\n".join(map(str, up))


def test_linear_check_does_not_import_kkl_casadi(graph):
    bad = ig.forbidden_imports(graph)
    assert not bad, "\n".join(map(str, bad))


def test_every_module_has_a_layer(graph):
    assert not ig.unlayered(graph)


def _write(root: Path, files: dict):
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_the_checker_finds_a_cycle_an_upward_and_a_forbidden_import(tmp_path):
    # pkg.low (layer 0) imports pkg.high (layer 1) inside a function; pkg.high imports pkg.low
    # back; the stand-alone ``lone`` imports pkg; pkg.sub.mod is reached as ``from .sub import mod``
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low.py": """\
            def f():
                from .high import g
                return g
            """,
        "pkg/high.py": """\
            from . import low
            from .sub import mod

            def g():
                return low, mod
            """,
        "pkg/sub/__init__.py": "",
        "pkg/sub/mod.py": "import os\n",
        "lone/__init__.py": "from pkg.sub import mod\n",
    })
    layers = {"lone": 0, "pkg": 2, "pkg.low": 0, "pkg.high": 1, "pkg.sub": 0}
    g = ig.build_graph(tmp_path, ("pkg", "lone"))
    edges = {(i.src, i.dst) for i in g.imports}
    assert edges == {("pkg.low", "pkg.high"), ("pkg.high", "pkg.low"),
                     ("pkg.high", "pkg.sub.mod"), ("lone", "pkg.sub.mod")}
    assert ig.file_cycles(g) == [["pkg.high", "pkg.low"]]
    assert ig.folder_cycles(g) == [["pkg.high", "pkg.low"]]
    up = ig.upward_imports(g, layers, exact={"pkg"})
    assert [(i.src, i.dst, i.line) for i in up] == [("pkg.low", "pkg.high", 2)]
    bad = ig.forbidden_imports(g, (("lone", "pkg"),))
    assert [(i.src, i.dst) for i in bad] == [("lone", "pkg.sub.mod")]
    assert ig.unlayered(g, layers, exact={"pkg"}) == []
    assert ig.unlayered(g, {"pkg.low": 0}) == ["lone", "pkg", "pkg.high", "pkg.sub",
                                               "pkg.sub.mod"]
    assert len(ig.problems(g, layers, {"pkg"}, (("lone", "pkg"),))) == 4


def test_the_checker_passes_a_clean_package(tmp_path):
    _write(tmp_path, {"pkg/__init__.py": "from . import b\n", "pkg/a.py": "import sys\n",
                      "pkg/b.py": "from .a import sys\n"})
    g = ig.build_graph(tmp_path, ("pkg",))
    assert {(i.src, i.dst) for i in g.imports} == {("pkg", "pkg.b"), ("pkg.b", "pkg.a")}
    assert ig.problems(g, {"pkg": 2, "pkg.a": 0, "pkg.b": 1}, {"pkg"}, ()) == []


def _python(code: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, text=True,
                          capture_output=True, timeout=300)


def test_import_linear_check_does_not_load_torch():
    res = _python("import sys, linear_check; print('torch' in sys.modules)")
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "False"


@pytest.mark.parametrize("how", ["python -m kkl_casadi", "kkl-casadi"])
def test_help_does_not_load_torch(how):
    # the same code path as the command: ``python -m`` runs kkl_casadi/__main__.py, the
    # installed script calls kkl_casadi.job.cli:main; --help ends in SystemExit(0)
    run = ("runpy.run_module('kkl_casadi', run_name='__main__', alter_sys=True)"
           if how.startswith("python") else
           "from kkl_casadi.job.cli import main; main()")
    code = textwrap.dedent(f"""\
        import runpy, sys
        sys.argv = ['kkl-casadi', '--help']
        try:
            {run}
        except SystemExit as exc:
            code = exc.code
        else:
            code = 'no exit'
        print(sorted(m for m in sys.modules if m.startswith('kkl_casadi')))
        print('EXIT', code, 'TORCH', 'torch' in sys.modules)
        """)
    res = _python(code)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert "usage:" in res.stdout
    assert lines[-1] in ("EXIT 0 TORCH False", "EXIT None TORCH False"), \
        f"{lines[-1]}; kkl_casadi modules loaded: {lines[-2]}"
