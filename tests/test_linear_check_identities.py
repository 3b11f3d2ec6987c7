"""Identities of Appendix A on seeded random systems, and the converse (heuristic F)."""

import control
import numpy as np
import pytest
import scipy.linalg as sla

import linear_check as lc


def random_plant(n, seed):
    """Seeded random plant; ny grows with n so that S stays well conditioned."""
    rng = np.random.default_rng(1000 * n + seed)
    ny = 1 + n // 3 + seed % 2
    A = rng.standard_normal((n, n)) / np.sqrt(n)
    C = rng.standard_normal((ny, n))
    B = rng.standard_normal((n, n))
    Q = B @ B.T / n + 0.1 * np.eye(n)
    D = rng.standard_normal((ny, ny))
    R = D @ D.T + 0.5 * np.eye(ny)
    return A, C, Q, R


@pytest.mark.parametrize("n", range(1, 21))
def test_random_systems_all_identities(n):
    A, C, Q, R = random_plant(n, seed=0)
    res = lc.check(A, C, Q, R, seed=n)
    assert res.passed, res.report()
    # the tolerances stay tight on these well-conditioned plants
    for name in ("filter_are_residual", "info_are_residual", "lyapunov_identity",
                 "sylvester_residual", "F_T_equals_T_A_KC", "left_inverse"):
        assert res.checks[name].value <= 1e-12, (name, res.checks[name])
    assert res.checks["psi_equals_K_opt"].tol <= 1e-7
    # independent references: residuals recomputed here, python-control's own lyap, scipy
    S, P, K = res.S, res.P, res.K
    Ri = np.linalg.inv(R)
    np.testing.assert_allclose(A @ S + S @ A.T + Q, S @ C.T @ Ri @ C @ S,
                               atol=1e-10 * np.linalg.norm(S) ** 2 * np.linalg.norm(C) ** 2)
    np.testing.assert_allclose(P @ S, np.eye(n), atol=1e-10)
    np.testing.assert_allclose(K, S @ C.T @ Ri, rtol=1e-12, atol=1e-14)
    Acl = A - K @ C
    assert np.max(np.linalg.eigvals(Acl).real) < 0
    # S is the error covariance of the optimal gain (Lyapunov equation, python-control)
    W = Q + K @ R @ K.T
    S_lyap = control.lyap(Acl, 0.5 * (W + W.T))  # python-control refuses roundoff asymmetry
    np.testing.assert_allclose(S_lyap, S, rtol=1e-9, atol=1e-12)
    # the Sylvester solution against a dense Kronecker solve
    F, G, T = res.F, res.G, res.T
    L = np.kron(np.eye(n), F) - np.kron(A.T, np.eye(n))
    T_k = np.linalg.solve(L, -(G @ C).reshape(-1, order="F")).reshape((n, n), order="F")
    np.testing.assert_allclose(T_k, T, rtol=1e-8, atol=1e-10 * np.abs(T).max())
    np.testing.assert_allclose(np.linalg.solve(T, G), K, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_random_systems_lifted_nz_2nx(n):
    A, C, Q, R = random_plant(n, seed=1)
    res = lc.check(A, C, Q, R, nz=2 * n, seed=n)
    assert res.passed, res.report()
    assert res.T.shape == (2 * n, n) and res.F.shape == (2 * n, 2 * n)
    np.testing.assert_allclose(res.tau, np.linalg.pinv(res.T), atol=1e-12)
    np.testing.assert_allclose(res.tau @ res.G, res.K, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(res.Sigma, res.S, rtol=1e-9, atol=1e-12)
    assert res.diagnostics["transversal_leak"] < 1e-10
    assert res.diagnostics["transversal_injection"] < 1e-10


def test_vdp_lifted_leak_exceeds_kalman():
    """nz = 4 on the VdP linearization: Psi = K_opt always, covariance = S iff no leak."""
    A, C, Q, R = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]]), np.eye(2), 1.0
    are = lc.solve_filter_are(A, C, Q, R)
    T = lc.random_well_conditioned(4, 2, seed=0)
    ratios = []
    for s in range(4):
        g_perp, M12 = lc.random_transversal(4, 2, 1, seed=s)
        o = lc.lifted_observer(A, C, are.K_opt, T, M22=-3 * np.eye(2), g_perp=g_perp, M12=M12)
        np.testing.assert_allclose(o.tau @ o.G, are.K_opt, rtol=1e-12)  # locally optimal
        assert lc.sylvester_residual(o.T, o.F, o.G, A, C) < 1e-14
        inj = lc.transversal_injection(o.G, o.T, o.tau)
        np.testing.assert_allclose(inj, np.linalg.norm(o.N.T @ o.G, 2), rtol=1e-12)
        np.testing.assert_allclose(inj, np.linalg.norm(g_perp, 2), rtol=1e-12)
        np.testing.assert_allclose(lc.transversal_leak(o.F, o.T, o.tau),
                                   np.linalg.norm(o.tau @ o.F @ o.N, 2), rtol=1e-12)
        Sx = lc.kkl_error_covariance(o.F, o.G, o.T, o.tau, A, C, Q, R)
        assert np.linalg.eigvalsh(Sx - are.S)[0] > -1e-12  # Kalman optimality
        ratios.append(np.trace(Sx) / np.trace(are.S) - 1)
        # only one of the two transversal parts: no leak, exactly S
        for gp, m12 in ((g_perp, None), (None, M12)):
            o2 = lc.lifted_observer(A, C, are.K_opt, T, M22=-3 * np.eye(2), g_perp=gp, M12=m12)
            np.testing.assert_allclose(
                lc.kkl_error_covariance(o2.F, o2.G, o2.T, o2.tau, A, C, Q, R), are.S,
                rtol=1e-11)
    assert min(ratios) > 1e-4 and max(ratios) > 0.1, ratios
    np.testing.assert_allclose(ratios, [5.75968e-4, 5.33092e-2, 5.87411e-2, 2.56102e-1],
                               rtol=1e-4)


def test_heuristic_converse_trace_above_kalman():
    A, C, Q, R = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]]), np.eye(2), 1.0
    are = lc.solve_filter_are(A, C, Q, R)
    for kind in ("bessel", "diagonal"):
        for omega in (0.5, 1.0, 3.0):
            F, G = lc.heuristic_observer(2, 1, kind=kind, omega=omega, seed=2)
            np.testing.assert_allclose(np.sort(np.linalg.eigvals(F).real),
                                       np.sort(lc.heuristic_poles(2, kind, omega).real))
            T = lc.solve_kkl_sylvester(F, G, A, C)
            np.testing.assert_allclose(T, sla.solve_sylvester(F, -A, -G @ C), rtol=1e-10)
            Psi = np.linalg.solve(T, G)
            Sig = lc.observer_error_covariance(A, C, Q, R, Psi)
            # nz = nx: the KKL latent covariance maps to the same Sigma_Psi
            np.testing.assert_allclose(
                lc.kkl_error_covariance(F, G, T, np.linalg.inv(T), A, C, Q, R), Sig,
                rtol=1e-10)
            np.testing.assert_allclose(Sig, control.lyap(A - Psi @ C, Q + Psi @ Psi.T),
                                       rtol=1e-10)
            assert np.trace(Sig) > np.trace(are.S) * (1 + 1e-6)
            res = lc.check(A, C, Q, R, F=F, G=G)
            assert res.mode == "heuristic" and not res.passed
            assert "psi_equals_K_opt" in res.failed and "covariance_equals_S" in res.failed
            assert res.checks["sylvester_residual"].passed and res.checks["T_recovered"].passed
            assert res.diagnostics["trace_ratio_Sigma_over_S"] > 1


def test_kalman_gain_is_stationary_minimum():
    """tr Sigma_Psi has a strict minimum at K_opt (finite differences around it)."""
    A, C, Q, R = random_plant(4, seed=0)
    are = lc.solve_filter_are(A, C, Q, R)
    base = np.trace(lc.observer_error_covariance(A, C, Q, R, are.K_opt))
    np.testing.assert_allclose(base, np.trace(are.S), rtol=1e-11)
    rng = np.random.default_rng(0)
    for _ in range(5):
        D = rng.standard_normal(are.K_opt.shape)
        h = 1e-4
        tp = np.trace(lc.observer_error_covariance(A, C, Q, R, are.K_opt + h * D))
        tm = np.trace(lc.observer_error_covariance(A, C, Q, R, are.K_opt - h * D))
        assert tp > base and tm > base
        assert abs(tp - tm) / (2 * h) < 1e-6 * base  # zero gradient
        assert (tp + tm - 2 * base) / h**2 > 0  # positive curvature


def test_given_F_with_matching_spectrum_is_completed_to_optimal():
    A, C, Q, R = random_plant(3, seed=0)
    are = lc.solve_filter_are(A, C, Q, R)
    Tm = lc.random_well_conditioned(3, seed=7)
    F = Tm @ (A - are.K_opt @ C) @ np.linalg.inv(Tm)  # only F given, no G
    res = lc.check(A, C, Q, R, F=F, seed=1)
    assert res.mode == "matched" and res.passed, res.report()
    np.testing.assert_allclose(res.F @ res.T, res.T @ (A - are.K_opt @ C), atol=1e-12)
    # a latent F with an extra (transversal) pole and nz = 4 > nx = 3
    F4 = sla.block_diag(F, np.array([[-5.0]]))
    res4 = lc.check(A, C, Q, R, F=F4, seed=1)
    assert res4.mode == "matched" and res4.passed, res4.report()


def test_matched_square_observer_and_poles_to_real_matrix():
    A, C, Q, R = random_plant(2, seed=0)
    are = lc.solve_filter_are(A, C, Q, R)
    T = lc.random_well_conditioned(2, seed=0)
    F, G = lc.matched_square_observer(A, C, are.K_opt, T)
    o = lc.lifted_observer(A, C, are.K_opt, T)
    np.testing.assert_allclose(F, o.F, atol=1e-13)
    np.testing.assert_allclose(G, o.G, atol=1e-13)
    M = lc.poles_to_real_matrix([-1.0, -2 + 3j, -2 - 3j])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(M)),
                               np.sort_complex([-1.0, -2 + 3j, -2 - 3j]), atol=1e-13)
    s = np.linalg.svd(lc.random_well_conditioned(5, 3, seed=1, cond=7.0), compute_uv=False)
    np.testing.assert_allclose(s[0] / s[-1], 7.0, rtol=1e-12)
    np.testing.assert_array_equal(lc.random_well_conditioned(4, seed=3),
                                  lc.random_well_conditioned(4, seed=3))
