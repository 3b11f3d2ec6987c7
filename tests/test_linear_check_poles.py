"""Latent poles that collide with eigenvalues of A: linear_check picks others where it chose
them, and otherwise names the input to change (never "move the poles of F" for an F the user
did not give)."""

import json

import numpy as np
import pytest
import scipy.linalg as sla

import linear_check as lc

I2 = np.eye(2)


def _one_line_advice(exc):
    msg = str(exc.value)
    assert "\n" not in msg
    assert "move the poles" not in msg.lower()
    return msg


def test_unobservable_mode_in_the_built_matched_F():
    """A = diag(1, -1), C = [1, 0]: the mode -1 is unseen, so sigma(A - K_opt C) =
    {-sqrt2, -1} (the scalar ARE of the seen mode: 2 s + 1 - s^2 = 0, pole -(s - 1) = -sqrt2)
    and the F that check() builds has the eigenvalue -1 of A."""
    A, C = np.diag([1.0, -1.0]), np.array([[1.0, 0.0]])
    S = sla.solve_continuous_are(A.T, C.T, I2, np.eye(1))
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A - S @ C.T @ C).real),
                               [-np.sqrt(2.0), -1.0], rtol=1e-14)
    for nz in (None, 4):
        with pytest.raises(lc.SylvesterNotUniqueError) as exc:
            lc.check(A, C, I2, 1.0, nz=nz)
        msg = _one_line_advice(exc)
        assert "intersect at -1" in msg and "stable mode(s) -1 that y does not see" in msg
        assert '"C"' in msg and '"A", "C", "Q"' in msg
    # following the advice works: measure the mode ...
    res = lc.check(A, np.eye(2), I2, 1.0)
    assert res.passed, res.report()
    # ... or keep the observable part (x1' = x1 + w1, y = x1)
    res = lc.check([[1.0]], [[1.0]], 1.0, 1.0)
    assert res.passed, res.report()
    np.testing.assert_allclose(res.S, [[1.0 + np.sqrt(2.0)]], rtol=1e-14)
    # the other claim of the message: an F that avoids -1 gives T e2 = 0 (T A e2 = -T e2 =
    # F T e2 with -1 not in sigma(F)), a T that is not injective
    F, G = np.diag([-2.0, -3.0]), np.array([[1.0], [1.0]])
    T = sla.solve_sylvester(F, -A, -G @ C)
    np.testing.assert_array_equal(T[:, 1], 0.0)
    with pytest.raises(lc.IllConditionedError, match='does not see.*a row of "C"'):
        lc.check(A, C, I2, 1.0, F=F, G=G)


def test_unobservable_mode_from_the_command_line(tmp_path, capsys):
    from linear_check.__main__ import main
    path = tmp_path / "unseen.json"
    path.write_text(json.dumps({"A": [[1.0, 0.0], [0.0, -1.0]], "C": [[1.0, 0.0]],
                                "Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[1.0]]}))
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"linear_check: error: {path}: SylvesterNotUniqueError: ")
    assert '"C"' in err and "move the poles" not in err.lower()


def test_optimal_pole_on_an_observable_eigenvalue():
    r"""A = diag(-1, -2), C = [1, 1], Q = b b^T with b = (2, -3), R = 1. With
    n(s) = b1 (s + 2) + b2 (s + 1) = 1 - s the closed-loop polynomial obeys
    Delta_c(s) Delta_c(-s) = (1 - s^2)(4 - s^2) + (1 - s)(1 + s) = (1 - s^2)(5 - s^2), so
    sigma(A - K_opt C) = {-1, -sqrt5}: the weights put an optimal pole on the seen mode -1."""
    A, C = np.diag([-1.0, -2.0]), np.array([[1.0, 1.0]])
    b = np.array([[2.0], [-3.0]])
    S = sla.solve_continuous_are(A.T, C.T, b @ b.T, np.eye(1))
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A - S @ C.T @ C).real),
                               [-np.sqrt(5.0), -1.0], rtol=1e-12)
    with pytest.raises(lc.SylvesterNotUniqueError) as exc:
        lc.check(A, C, b @ b.T, 1.0)
    msg = _one_line_advice(exc)
    assert "intersect at -1" in msg and '"Q"' in msg and '"R"' in msg and '"F"' in msg
    assert "does not see" not in msg
    # another shape of Q moves the pole off -1
    res = lc.check(A, C, b @ b.T + 0.1 * I2, 1.0)
    assert res.passed, res.report()


def test_user_F_sharing_an_eigenvalue_names_the_key():
    F = np.diag([-1.0, -2.0])
    A = np.diag([-1.0, 3.0])
    for G in ([[1.0], [1.0]], None):
        with pytest.raises(lc.SylvesterNotUniqueError) as exc:
            lc.check(A, [[1.0, 1.0]], I2, 1.0, F=F, G=G)
        msg = str(exc.value)
        assert "\n" not in msg and 'the given "F"' in msg and 'change "F"' in msg
        assert "sigma(A) = {-1, 3}" in msg


def test_default_transversal_pole_moves_off_sigma_A():
    """The transversal pole of a lifted observer defaults to 2 min Re sigma(A - K C); here that
    is an eigenvalue of A and linear_check takes 1.5 times it instead.

    A = diag(-6, 1), C = [1, 1], K = (-12/7, 12/7): A - K C has trace -5 - k1 - k2 = -5 and
    determinant -6 + 6 k2 - k1 = 6, so poles {-2, -3}; 2 * (-3) = -6 is in sigma(A)."""
    A, C = np.diag([-6.0, 1.0]), np.array([[1.0, 1.0]])
    K = np.array([[-12.0 / 7.0], [12.0 / 7.0]])
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(A - K @ C).real), [-3.0, -2.0],
                               rtol=1e-14)
    T = lc.random_well_conditioned(4, 2, seed=0)
    o = lc.lifted_observer(A, C, K, T)
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(o.F).real), [-9.0, -9.0, -3.0, -2.0],
                               rtol=1e-12)
    o2 = lc.lifted_observer(A, C, K, T)
    np.testing.assert_array_equal(o.F, o2.F)  # deterministic
    # the Sylvester equation is now uniquely solvable and returns the immersion used
    T_kron = np.linalg.solve(np.kron(I2, o.F) - np.kron(A.T, np.eye(4)),
                             -(o.G @ C).reshape(-1, order="F")).reshape((4, 2), order="F")
    np.testing.assert_allclose(T_kron, T, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lc.solve_kkl_sylvester(o.F, o.G, A, C), T, rtol=0, atol=1e-12)


def test_heuristic_observer_avoids_sigma_A():
    """A with the default latent poles as eigenvalues. Those are the 2nd-order Bessel poles
    normalized to a -3 dB frequency of 1: H(s) = 3 / (s^2 + 3 s + 3) has
    |H(jw)|^2 = 9 / (w^4 + 3 w^2 + 9) = 1/2 at w_c^2 = 3 (sqrt5 - 1) / 2, so the poles are
    (-3/2 +- j sqrt3/2) / w_c."""
    wc = np.sqrt(3.0 * (np.sqrt(5.0) - 1.0) / 2.0)
    p = np.array([-1.5 + 0.5j * np.sqrt(3.0), -1.5 - 0.5j * np.sqrt(3.0)]) / wc
    np.testing.assert_allclose(np.sort_complex(lc.heuristic_poles(2)), np.sort_complex(p),
                               rtol=1e-14)
    A = lc.poles_to_real_matrix(p)
    C = np.array([[1.0, 0.0]])
    F, G = lc.heuristic_observer(2, 1, seed=0)
    with pytest.raises(lc.SylvesterNotUniqueError) as exc:
        lc.solve_kkl_sylvester(F, G, A, C)
    assert "avoid=A" in str(exc.value)
    # avoid=A: omega is multiplied by 1.25, the poles become 1.25 p
    F, G = lc.heuristic_observer(2, 1, seed=0, avoid=A)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(F)), np.sort_complex(1.25 * p),
                               rtol=1e-14)
    T = lc.solve_kkl_sylvester(F, G, A, C)
    np.testing.assert_allclose(T @ A, F @ T + G @ C, rtol=0, atol=1e-13)
    # eigenvalues given as a list, the 'diagonal' kind (-omega, -2 omega) from omega = 2:
    # 2 and 2.5 hit -2 and -5, so two steps give omega = 2 * 1.25^2 = 3.125
    F, _ = lc.heuristic_observer(2, 1, kind="diagonal", omega=2.0, avoid=[-2.0, -5.0],
                                 seed=0)
    np.testing.assert_allclose(np.sort(np.diag(F)), [-6.25, -3.125], rtol=1e-14)
    # no collision: the poles are left alone
    F0, _ = lc.heuristic_observer(2, 1, avoid=np.diag([-7.0, 2.0]), seed=0)
    np.testing.assert_array_equal(F0, lc.poles_to_real_matrix(lc.heuristic_poles(2)))
    # explicit poles are the caller's choice: refused with the keyword to change
    with pytest.raises(lc.SylvesterNotUniqueError, match="pass other poles="):
        lc.heuristic_observer(2, 1, poles=[-1.0, -2.0], avoid=np.diag([-2.0, 1.0]))
