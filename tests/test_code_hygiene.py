"""Library code says what it is and why, not what it once measured (issue 38).

The docstrings and comments of ``kkl_casadi/`` and ``linear_check/`` must hold no measured
figures — ratios such as ``1.18×`` the EKF, timings such as ``took 55 s``, statistics such as
``median 0.071``, measured percentages — those belong in docs/results.md, which the code
points to; and every ``tests/*.py`` file they name must exist.  Constants that are the code
(defaults, tolerances such as ``1e-12``, equations such as ``2nx + 1``, shapes such as
``4 × 4``) are not figures and are not matched.
"""

import ast
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TESTS = ROOT / "tests"
LIBRARY = sorted(p for d in ("kkl_casadi", "linear_check") for p in (ROOT / d).rglob("*.py"))

_NUM = r"\d+(?:\.\d+)?"
_DEC = r"\d*\.\d+"
_TIME_UNIT = r"(?:s|ms|µs|us|sec|secs|seconds?|min|mins|minutes?|h|hours?)"

#: name -> pattern of a measured figure in prose
FIGURES = {
    # 1.18x, 1.18×, 3.2× the EKF, 11.6× to 1.68× (not shapes: 4 × 4, 64×3)
    "ratio": re.compile(rf"(?<![\w.]){_NUM}\s?[x×](?![\w(\[])(?!\s*\d)"),
    "times": re.compile(rf"(?<![\w.]){_DEC}\s*times\b|(?<![\w.]){_NUM}[- ]fold\b"),
    # 0.083 → 0.0032
    "arrow": re.compile(rf"(?<![\w.]){_DEC}\s*(?:→|->)\s*{_DEC}(?![\w.])"),
    # Test M 1.251, Test-W RMSE 0.644, the EKF's 0.14, EKF 0.566
    "score": re.compile(
        rf"\b(?:Test[- ][MWN]|EKF|UKF|MHE)(?:'s)?\s*(?:RMSE\s*)?(?:is\s+|was\s+|=\s*|:\s*|of\s+)?"
        rf"{_DEC}(?![\w.])"),
    "factor": re.compile(rf"\bby a factor(?: of)?\s+(?:about\s+|~\s*)?{_NUM}"),
    # took 55 s, in 834 s, after 12.5 min, ~40 ms
    "duration": re.compile(
        rf"(?:\b(?:took|takes|take|taking|in|after|costs?|spent|ran|runs?|lasted|needs?|"
        rf"wall(?:[- ]time)?)\s+(?:about\s+|~\s*)?|~\s*){_NUM}\s*{_TIME_UNIT}\b"),
    "duration_long": re.compile(rf"(?<![\w.]){_NUM}\s*(?:min|mins|minutes|hours)\b"),
    # median 0.071, worst 3.21, RMSE is 3.7, the mean = 0.12
    "statistic": re.compile(
        rf"\b(?:median|mean|worst|best|average|rmse|mse)\s*(?:is\s+|was\s+|=\s*|:\s*|of\s+)?"
        rf"{_DEC}(?![\w.])", re.IGNORECASE),
    # went from 1.90 to 1.08, off by 5.6e-8, reaches 0.64
    "change": re.compile(
        rf"\b(?:went|dropped|rose|fell|grew|shrank|came|improved|worsened)\s+(?:from|to)\s+"
        rf"{_NUM}|\boff by\s+(?:about\s+|~\s*)?{_NUM}|"
        rf"\b(?:reached|reaches|scored|scores|gave|gives)\s+(?:about\s+|~\s*)?{_DEC}(?![\w.])"),
    # 2.85 %, 124 % off, within 3 % (not a code constant such as "from 10 % to 100 %")
    "percent": re.compile(
        rf"(?<![\w.]){_DEC}\s*%|(?<![\w.])\d+\s*%\s*(?:off|error|faster|slower|better|worse|"
        rf"lower|higher|smaller|larger|more|less)\b|\b(?:by|within)\s+\d+\s*%"),
    # epoch 95 of 42, converges on 100 of 100, 12 of 12 scored
    "count": re.compile(r"\b(?:epoch|step|iteration|seed|on|in)\s+\d+\s+of\s+(?:the\s+)?\d+\b"),
}

#: (file relative to the root, text of the line) -> why it is not a measured figure.
#: Keep it short: a figure that is derived (not measured) can usually be written as its
#: derivation instead.
ALLOWED = {
}

_TEST_FILE = re.compile(r"(?<![\w/.])(?:tests/)?(test_\w+|helpers|import_graph)\.py(?:::(\w+))?")


def prose(path: Path):
    """``(line, text)`` of every comment and bare string (docstrings included) of a file."""
    src = path.read_text(encoding="utf-8")
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string
    for node in ast.walk(ast.parse(src)):
        if (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)):
            for i, line in enumerate(node.value.value.splitlines()):
                yield node.value.lineno + i, line


def figure_hits(text: str) -> list[str]:
    """Names of the :data:`FIGURES` patterns that match ``text``."""
    return [name for name, pat in FIGURES.items() if pat.search(text)]


def missing_tests(text: str) -> list[str]:
    """``tests/*.py`` files (and ``file::test`` names) in ``text`` that do not exist."""
    out = []
    for m in _TEST_FILE.finditer(text):
        path = TESTS / f"{m.group(1)}.py"
        if not path.is_file():
            out.append(m.group(0))
        elif m.group(2) and not re.search(rf"^\s*def {m.group(2)}\b",
                                          path.read_text(encoding="utf-8"), re.M):
            out.append(m.group(0))
    return out


def findings(path: Path) -> list[str]:
    rel = path.relative_to(ROOT).as_posix()
    out = []
    for line, text in sorted(set(prose(path))):
        if (rel, text.strip()) in ALLOWED:
            continue
        for name in figure_hits(text):
            out.append(f"{rel}:{line}: measured figure ({name}): {text.strip()}")
        for name in missing_tests(text):
            out.append(f"{rel}:{line}: names a test that does not exist ({name}): "
                       f"{text.strip()}")
    return out


@pytest.mark.parametrize("path", LIBRARY, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_measured_figures_and_no_missing_tests_in_library_prose(path):
    found = findings(path)
    assert not found, "\n".join(found)


def test_allow_list_entries_still_exist():
    lines = {(p.relative_to(ROOT).as_posix(), t.strip()) for p in LIBRARY for _, t in prose(p)}
    assert not set(ALLOWED) - lines


@pytest.mark.parametrize("text", [
    "on validation trajectories the learned observer went from 11.6× to 1.68× the EKF",
    "Rössler Test M median 1.183x the EKF (worst 1.279x)",
    "3.2× the EKF", "~1.5× faster on CPU", "it is 2x faster",
    "the polish took 55 s", "stage 1 in 834 s", "a run takes about 12.5 min", "25.7 min",
    "median 0.071", "with R = 1 the EKF's Test-M RMSE is 3.7", "(median 1.116, worst 1.152)",
    "the VdP anchor was then off by 5.6e-8 relative", "the EKF reaches 0.64",
    "kkl_opt_latent went from 1.90", "interior error 2.85 %", "differ by 124 %",
    "42.5 % of its states", "the best weights came at epoch 95 of 42",
    "the gain mismatch falls 26-fold (0.083 → 0.0032)", "Test M 1.251, 1.723",
    "against the EKF's 0.14", "EKF 0.566", "Test-W RMSE 0.644",
    "converges on 100 of 100 trajectories", "moves the accuracy by a factor 1.6",
])
def test_the_patterns_catch_measured_figures(text):
    assert figure_hits(text), text


@pytest.mark.parametrize("text", [
    "``2 nx + 1`` rates in ``[0.2, 2]``", "relative 1e-12", "default ``1e-4 · λ_min(ref)``",
    "on a (B, n, n) batch of a few 4 × 4 matrices", "cheap: e.g. 64×3",
    "X = [−2.5, 2.5]×[−3.5, 3.5]", "the box grows from 10 % to 100 % about the equilibrium",
    "90 % of the samples are taken along trajectories", "simulated for 30 s",
    "horizon : float, default 30.0", "``R = 10⁻²``", "ε²/(4h²) relative — below 10⁻⁶",
    "the mean of the two runs", "the best of 3 restarts", "``x (..., nx)``",
    "Torricelli outflow ``a_i √(2 g h_i)``", "dt = 0.05", "a step of 1.25",
    "sensor gain 3x₁² reaches 19 at the edge", "step k (t_k -> t_{k+1}) uses u[:, k]",
    "0x1F", "tanh(x)", "seeds 0, 1, 2", "float32 → float64", "R = 1 ↔ R = 10⁻²",
    "Test M (measurement noise, sigma_v = 0.5)", "``x (nx) -> P̂⁻¹(x) (nx × nx)``",
])
def test_the_patterns_leave_code_constants_alone(text):
    assert not figure_hits(text), (text, figure_hits(text))


def test_missing_test_files_are_found():
    assert missing_tests("derivation in tests/test_characteristics.py") == [
        "tests/test_characteristics.py"]
    assert missing_tests("(tests/test_riccati.py)") == []
    assert missing_tests("checked in test_riccati_gram.py") == []
    assert missing_tests("tests/test_riccati.py::test_no_such_test") == [
        "tests/test_riccati.py::test_no_such_test"]
    assert missing_tests("tests/test_riccati.py::test_anchor_is_exact_for_any_parameters") == []
    assert missing_tests("the option test_input of a run") == []
