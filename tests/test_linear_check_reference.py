"""linear_check against published Riccati solutions (tests/data/linear_cases.json)."""

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import linear_check as lc

CASES = json.loads((Path(__file__).parent / "data" / "linear_cases.json").read_text())["cases"]


def _filter_problem(case):
    """(A, C, Q, R, S_ref, K_ref, poles_ref) of a reference case, in filter form."""
    if case["kind"] == "lqe":
        A, Gn, C = (np.array(case[k], float) for k in ("A", "G", "C"))
        Q = Gn @ np.array(case["QN"], float) @ Gn.T  # noise enters through G
        R = np.array(case["RN"], float)
        S, K = np.array(case["P"], float), np.array(case["L"], float)
        if "E" in case:
            poles = np.array(case["E"], complex)
        else:
            poles = np.array(case["E_real"]) + 1j * np.array(case["E_imag_abs"]) * [-1, 1]
    else:  # regulator form A'X + XA - XBR^-1B'X + Q = 0  <=>  filter with A_f = A', C_f = B'
        Ar, B = np.array(case["A"], float), np.array(case["B"], float)
        if "Q_from_C" in case:
            c = np.array(case["Q_from_C"], float)
            Q = c.T @ c
        else:
            Q = np.array(case["Q"], float)
        A, C, R = Ar.T, B.T, np.array(case["R"], float)
        S = np.array(case["X"], float)
        K = np.array(case["gain"], float).T if "gain" in case else None
        poles = np.array(case["closed_loop_eigs"], complex) if "closed_loop_eigs" in case \
            else None
    return A, C, Q, R, S, K, poles


def _atol(case, ref):
    # a value printed with d significant digits is exact to half a unit of the last digit
    return 0.5 * 10.0 ** (1 - case["digits"]) * np.max(np.abs(ref)) * 1.01 + 1e-15


def _sorted(p):
    p = np.asarray(p, complex)
    return p[np.lexsort((p.imag, p.real))]


SOLVABLE = [c for c in CASES if c["name"] != "CAREX 1.2"]


@pytest.mark.parametrize("case", SOLVABLE, ids=[c["name"] for c in SOLVABLE])
def test_reference_solution(case):
    A, C, Q, R, S_ref, K_ref, poles_ref = _filter_problem(case)
    are = lc.solve_filter_are(A, C, Q, R)
    # digits == 15 means exact to roundoff: hold those to 1e-13 relative
    tolS = 1e-13 * np.max(np.abs(S_ref)) if case["digits"] >= 15 else _atol(case, S_ref)
    np.testing.assert_allclose(are.S, S_ref, rtol=0, atol=tolS)
    n = A.shape[0]
    tolP = 1e-12 if case["digits"] >= 15 else \
        4 * np.linalg.cond(S_ref) * 0.5 * 10.0 ** (1 - case["digits"])
    np.testing.assert_allclose(are.P @ S_ref, np.eye(n), rtol=0, atol=tolP)
    if K_ref is not None:
        np.testing.assert_allclose(are.K_opt, K_ref, rtol=0,
                                   atol=1e-13 if case["digits"] >= 15 else _atol(case, K_ref))
    if poles_ref is not None:
        np.testing.assert_allclose(_sorted(are.poles), _sorted(poles_ref), rtol=0,
                                   atol=1e-13 if case["digits"] >= 15 else
                                   _atol(case, np.abs(poles_ref)))
    res = lc.check(A, C, Q, R, seed=3)
    assert res.passed, res.report()
    lifted = lc.check(A, C, Q, R, nz=2 * A.shape[0], seed=4)
    assert lifted.passed, lifted.report()
    np.testing.assert_allclose(lifted.Sigma, are.S, rtol=1e-10, atol=1e-12)


def test_double_integrator_closed_form():
    # filter form of the double integrator: S = [[sqrt3, 1], [1, sqrt3]] exactly
    A, C = np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 1.0]])
    are = lc.solve_filter_are(A, C, np.eye(2), 1.0)
    r3 = np.sqrt(3.0)
    np.testing.assert_allclose(are.S, [[r3, 1.0], [1.0, r3]], rtol=1e-14)
    np.testing.assert_allclose(are.K_opt, [[1.0], [r3]], rtol=1e-14)
    # closed-loop characteristic polynomial s^2 + sqrt3 s + 1
    np.testing.assert_allclose(np.poly(A - are.K_opt @ C), [1.0, r3, 1.0], rtol=1e-14)


def test_carex_1_2_information_matrix_does_not_exist():
    case = next(c for c in CASES if c["name"] == "CAREX 1.2")
    A, C, Q, R, S_ref, _, _ = _filter_problem(case)
    S, _ = lc.solve_filter_are_scipy(A, C, Q, R)  # the covariance exists ...
    np.testing.assert_allclose(S, S_ref, rtol=1e-12)
    assert np.linalg.matrix_rank(S_ref, tol=1e-10 * np.abs(S_ref).max()) == 1
    with pytest.raises(lc.InformationMatrixSingularError, match="P = S\\^-1 does not exist"):
        lc.solve_filter_are(A, C, Q, R)  # ... the information matrix does not
    with pytest.raises(lc.InformationMatrixSingularError):
        lc.check(A, C, Q, R)


def test_hamiltonian_solver_is_independent_of_scipy_care():
    case = next(c for c in CASES if c["name"] == "GNU Octave care test")
    A, C, Q, R, S_ref, _, _ = _filter_problem(case)
    S_h, K_h = lc.solve_filter_are_hamiltonian(A, C, Q, R)
    np.testing.assert_allclose(S_h, S_ref, atol=_atol(case, S_ref))
    np.testing.assert_allclose(S_h, sla.solve_continuous_are(A.T, C.T, Q, R), rtol=1e-12)
