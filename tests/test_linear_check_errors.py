"""Every bad input gets its typed, explained exception."""

import numpy as np
import pytest

import linear_check as lc
from kkl_casadi.errors import USER_ERRORS, KKLError

A2 = np.array([[0.0, 1.0], [-1.0, 1.0]])
C2 = np.array([[1.0, 0.0]])
I2 = np.eye(2)


def test_hierarchy():
    for name in lc.errors.__all__:
        cls = getattr(lc, name)
        assert issubclass(cls, lc.LinearCheckError) and issubclass(cls, ValueError)
        # linear_check stands alone (no kkl_casadi base class), yet the kkl-casadi command
        # catches its errors like its own
        assert not issubclass(cls, KKLError) and issubclass(cls, USER_ERRORS)


@pytest.mark.parametrize("args, match", [
    (([[0.0, 1.0, 2.0]], C2, I2, 1.0), "A must be square"),
    ((A2, [[1.0, 0.0, 0.0]], I2, 1.0), "C must have 2 columns"),
    ((A2, C2, np.eye(3), 1.0), "Q must be 2x2"),
    ((A2, C2, I2, np.eye(2)), "R must be 1x1"),
    ((A2, [1.0, 0.0], I2, 1.0), "2-D matrix"),
    ((A2, C2, "I", 1.0), "numeric matrix"),
])
def test_shape_errors(args, match):
    with pytest.raises(lc.ShapeError, match=match):
        lc.check(*args)


def test_non_finite():
    with pytest.raises(lc.NonFiniteError):
        lc.check([[np.nan, 1.0], [0.0, 1.0]], C2, I2, 1.0)


def test_symmetry_tolerance():
    Q = np.array([[1.0, 0.2], [0.2, 1.0]])
    Qr = Q.copy()
    Qr[0, 1] += 1e-14  # roundoff: accepted and symmetrized (python-control would refuse)
    res = lc.check(A2, C2, Qr, 1.0)
    assert res.passed
    np.testing.assert_array_equal(res.Q, res.Q.T)
    Qb = Q.copy()
    Qb[0, 1] += 1e-6
    with pytest.raises(lc.NotSymmetricError, match="must be symmetric"):
        lc.check(A2, C2, Qb, 1.0)
    Rb = np.array([[1.0, 0.0], [1e-3, 1.0]])
    with pytest.raises(lc.NotSymmetricError):
        lc.check(A2, np.eye(2), I2, Rb)


def test_definiteness():
    with pytest.raises(lc.NotPositiveSemidefiniteError, match="smallest eigenvalue"):
        lc.check(A2, C2, np.diag([1.0, -0.1]), 1.0)
    with pytest.raises(lc.NotPositiveDefiniteError):
        lc.check(A2, C2, I2, 0.0)
    with pytest.raises(lc.NotPositiveDefiniteError):
        lc.check(A2, np.eye(2), I2, np.diag([1.0, -1.0]))


def test_not_detectable():
    A = np.diag([1.0, -1.0])  # the unstable mode is not measured
    with pytest.raises(lc.NotDetectableError, match="not detectable"):
        lc.solve_filter_are(A, [[0.0, 1.0]], I2, 1.0)
    # reverse-Duffing-like marginal mode invisible in y
    with pytest.raises(lc.NotDetectableError):
        lc.check(np.zeros((2, 2)), [[1.0, 0.0]], I2, 1.0)
    # an unmeasured stable mode is detectable: the ARE is fine. The modes decouple: the seen
    # x1' = x1 + w1 has 2 s + 1 - s^2 = 0, s = 1 + sqrt2; the unseen x2' = -x2 + w2 keeps its
    # open-loop variance 1/2; the cross term obeys (1 - 1) s12 - s11 s12 = 0, so s12 = 0 ...
    are = lc.solve_filter_are(np.diag([1.0, -1.0]), [[1.0, 0.0]], I2, 1.0)
    np.testing.assert_allclose(are.S, np.diag([1.0 + np.sqrt(2.0), 0.5]), rtol=1e-14,
                               atol=1e-15)
    # ... but -1 stays in sigma(A - K C) = sigma(F): no matched KKL T is unique, and the
    # message says what to change (tests/test_linear_check_poles.py has the details)
    with pytest.raises(lc.SylvesterNotUniqueError, match='a row of "C" that sees it'):
        lc.check(np.diag([1.0, -1.0]), [[1.0, 0.0]], I2, 1.0)


def test_not_stabilizable():
    with pytest.raises(lc.NotStabilizableError, match="not stabilizable"):
        lc.solve_filter_are(np.diag([1.0, -1.0]), [[1.0, 1.0]], np.diag([0.0, 1.0]), 1.0)


def test_information_matrix_singular():
    # a stable mode without process noise: S singular, P does not exist
    with pytest.raises(lc.InformationMatrixSingularError):
        lc.solve_filter_are(np.diag([1.0, -1.0]), [[1.0, 1.0]], np.diag([1.0, 0.0]), 1.0)


def test_sylvester_not_unique():
    F = np.diag([-1.0, -2.0])
    A = np.diag([-1.0, 3.0])
    with pytest.raises(lc.SylvesterNotUniqueError, match="intersect"):
        lc.solve_kkl_sylvester(F, np.ones((2, 1)), A, [[1.0, 1.0]])
    with pytest.raises(lc.SylvesterNotUniqueError):
        lc.check(A, [[1.0, 1.0]], I2, 1.0, F=F, G=np.ones((2, 1)))


def test_ill_conditioned_T():
    T = np.array([[1.0, 1.0], [1.0, 1.0 + 1e-12]])
    with pytest.raises(lc.IllConditionedError, match="ill-conditioned"):
        lc.check(A2, C2, I2, 1.0, T=T)
    with pytest.raises(lc.IllConditionedError):
        lc.left_inverse(np.array([[1.0, 2.0], [2.0, 4.0], [0.0, 0.0]]))
    with pytest.raises(lc.ShapeError):
        lc.check(A2, C2, I2, 1.0, T=np.ones((1, 2)))


def test_not_controllable_and_not_hurwitz():
    F = np.diag([-1.0, -2.0])
    with pytest.raises(lc.NotControllableError):
        lc.check(A2, C2, I2, 1.0, F=F, G=[[1.0], [0.0]])
    with pytest.raises(lc.NotControllableError):
        lc.heuristic_observer(2, 1, poles=[-1.0, -2.0], G=[[0.0], [1.0]])
    with pytest.raises(lc.NotHurwitzError):
        lc.poles_to_real_matrix([-1.0, 0.5])
    with pytest.raises(lc.NotHurwitzError, match="A - Psi C must be Hurwitz"):
        lc.observer_error_covariance(A2, C2, I2, 1.0, np.zeros((2, 1)))
    are = lc.solve_filter_are(A2, C2, I2, 1.0)
    with pytest.raises(lc.NotHurwitzError):
        lc.lifted_observer(A2, C2, are.K_opt, lc.random_well_conditioned(4, 2), M22=np.eye(2))


def test_inconsistent_observer():
    are = lc.solve_filter_are(A2, C2, I2, 1.0)
    o = lc.lifted_observer(A2, C2, are.K_opt, lc.random_well_conditioned(3, 2, seed=1))
    with pytest.raises(lc.InconsistentObserverError, match="F T != T A - G C"):
        lc.kkl_error_covariance(o.F, o.G + 0.1, o.T, o.tau, A2, C2, I2, 1.0)
    with pytest.raises(lc.InconsistentObserverError, match="tau T != I"):
        lc.kkl_error_covariance(o.F, o.G, o.T, 2 * o.tau, A2, C2, I2, 1.0)


def test_argument_combinations():
    with pytest.raises(lc.ShapeError, match="G was given without F"):
        lc.check(A2, C2, I2, 1.0, G=np.ones((2, 1)))
    with pytest.raises(lc.ShapeError, match="give T or F"):
        lc.check(A2, C2, I2, 1.0, T=I2, F=-I2)
    with pytest.raises(lc.ShapeError, match="conjugate pairs"):
        lc.poles_to_real_matrix([-1 + 1j, -2 - 1j])
