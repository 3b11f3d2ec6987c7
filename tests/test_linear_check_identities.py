"""Identities of Appendix A on seeded random systems, and the converse (heuristic F).

The references are computed here, independently of the code under test: residuals of the
equations, Kronecker (vec) solves of the Lyapunov / Sylvester equations, closed forms.
"""

import numpy as np
import pytest
import scipy.linalg as sla

import linear_check as lc


def kron_lyap(M, W):
    """Solve M X + X M^T + W = 0 as (I kron M + M kron I) vec X = -vec W."""
    n = M.shape[0]
    L = np.kron(np.eye(n), M) + np.kron(M, np.eye(n))
    X = np.linalg.solve(L, -W.reshape(-1, order="F")).reshape((n, n), order="F")
    return 0.5 * (X + X.T)


def kron_sylvester(F, A, GC):
    """Solve T A = F T + GC, i.e. (I kron F - A^T kron I) vec T = -vec GC."""
    nz, nx = F.shape[0], A.shape[0]
    L = np.kron(np.eye(nx), F) - np.kron(A.T, np.eye(nz))
    return np.linalg.solve(L, -GC.reshape(-1, order="F")).reshape((nz, nx), order="F")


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
    # independent references. A symmetric PD S with a zero ARE residual and A - S C^T R^-1 C
    # Hurwitz is the unique stabilizing solution, so these three facts verify S.
    S, P, K = res.S, res.P, res.K
    Ri = np.linalg.inv(R)
    np.testing.assert_array_equal(S, S.T)
    assert np.linalg.eigvalsh(S)[0] > 0
    scale = np.linalg.norm(A) * np.linalg.norm(S) + np.linalg.norm(Q) \
        + np.linalg.norm(S @ C.T) ** 2 * np.linalg.norm(Ri)
    np.testing.assert_allclose(A @ S + S @ A.T + Q, S @ C.T @ Ri @ C @ S, rtol=0,
                               atol=1e-13 * scale)
    np.testing.assert_allclose(P @ S, np.eye(n), rtol=0, atol=1e-12 * np.linalg.cond(S))
    np.testing.assert_allclose(K, S @ C.T @ Ri, rtol=1e-13, atol=1e-15 * np.abs(K).max())
    Acl = A - K @ C
    assert np.max(np.linalg.eigvals(Acl).real) < 0
    # S is the error covariance of the optimal gain: (A - KC) S + S (A - KC)^T + Q + K R K^T = 0
    np.testing.assert_allclose(kron_lyap(Acl, Q + K @ R @ K.T), S, rtol=0,
                               atol=1e-11 * np.abs(S).max())
    # the matched observer: T solves T A = F T + G C (Kronecker solve) and T^-1 G = K_opt
    F, G, T = res.F, res.G, res.T
    np.testing.assert_allclose(kron_sylvester(F, A, G @ C), T, rtol=0,
                               atol=1e-10 * np.abs(T).max())
    np.testing.assert_allclose(np.linalg.solve(T, G), K, rtol=0, atol=1e-13 * np.abs(K).max())
    np.testing.assert_allclose(res.Sigma, S, rtol=0, atol=1e-11 * np.abs(S).max())


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_random_systems_lifted_nz_2nx(n):
    A, C, Q, R = random_plant(n, seed=1)
    res = lc.check(A, C, Q, R, nz=2 * n, seed=n)
    assert res.passed, res.report()
    assert res.T.shape == (2 * n, n) and res.F.shape == (2 * n, 2 * n)
    F, G, T, tau, K = res.F, res.G, res.T, res.tau, res.K
    np.testing.assert_allclose(tau, np.linalg.pinv(T), rtol=0, atol=1e-13 * np.abs(tau).max())
    np.testing.assert_allclose(tau @ T, np.eye(n), rtol=0, atol=1e-13)
    np.testing.assert_allclose(F @ T, T @ A - G @ C, rtol=0,
                               atol=1e-13 * np.abs(F).max() * np.abs(T).max())
    np.testing.assert_allclose(tau @ G, K, rtol=0, atol=1e-12 * np.abs(K).max())
    # the error covariance from the latent Lyapunov equation F Se + Se F^T + G R G^T +
    # T Q T^T = 0 (Kronecker solve) is the Kalman covariance: no transversal injection, leak
    Sx = tau @ kron_lyap(F, G @ R @ G.T + T @ Q @ T.T) @ tau.T
    np.testing.assert_allclose(Sx, res.S, rtol=0, atol=1e-11 * np.abs(res.S).max())
    np.testing.assert_allclose(res.Sigma, Sx, rtol=0, atol=1e-11 * np.abs(res.S).max())
    P_T = T @ tau  # projector on range T along ker tau
    assert np.linalg.norm((np.eye(2 * n) - P_T) @ G, 2) < 1e-12 * np.linalg.norm(G, 2)
    assert np.linalg.norm(tau @ F @ (np.eye(2 * n) - P_T), 2) < 1e-12 * np.linalg.norm(F, 2)


def eps_noise_intensity(K, g_perp, Q, R):
    """Intensity of [K; g_perp] v - [I; 0] w, the noise driving the lifted observer's error in
    the coordinates eps = W^-1 e of W = [T N].

    e = z - T x obeys e' = F e + G v - T w; with W^-1 F W = B = [[A - K C, M12],
    [-g_perp C, M22]], W^-1 T = [I; 0] and W^-1 G = [K; g_perp] this is
    eps' = B eps + [K; g_perp] v - [I; 0] w, and xhat - x = tau W eps = eps_1 (tau T = I,
    tau N = 0): the covariance of xhat - x needs neither T, N nor F.
    """
    nx = K.shape[0]
    Kg = np.vstack([K, g_perp])
    Wn = Kg @ R @ Kg.T
    Wn[:nx, :nx] += Q
    return Wn


def test_vdp_lifted_leak_exceeds_kalman():
    """nz = 4 on the VdP linearization: Psi = K_opt always, covariance = S iff no leak."""
    A, C, Q, R = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]]), np.eye(2), \
        np.eye(1)
    S = sla.solve_continuous_are(A.T, C.T, Q, R)  # reference S and K, computed here
    K = S @ C.T
    Acl = A - K @ C
    M22 = -3 * np.eye(2)
    T = lc.random_well_conditioned(4, 2, seed=0)
    ratios, ratios_ref = [], []
    for s in range(4):
        g_perp, M12 = lc.random_transversal(4, 2, 1, seed=s)
        o = lc.lifted_observer(A, C, K, T, M22=M22, g_perp=g_perp, M12=M12)
        np.testing.assert_allclose(o.tau @ o.G, K, rtol=1e-13)  # locally optimal
        np.testing.assert_allclose(o.F @ o.T, o.T @ A - o.G @ C, rtol=0, atol=1e-13)
        # N: orthonormal basis of ker tau; then F is W B W^-1 and G = T K + N g_perp
        np.testing.assert_allclose(o.tau @ o.N, 0.0, rtol=0, atol=1e-14)
        np.testing.assert_allclose(o.N.T @ o.N, np.eye(2), rtol=0, atol=1e-14)
        W = np.hstack([o.T, o.N])
        B = np.block([[Acl, M12], [-g_perp @ C, M22]])
        np.testing.assert_allclose(o.F, W @ B @ np.linalg.inv(W), rtol=0, atol=1e-13)
        np.testing.assert_allclose(o.G, T @ K + o.N @ g_perp, rtol=0, atol=1e-14)
        inj = lc.transversal_injection(o.G, o.T, o.tau)
        np.testing.assert_allclose(inj, np.linalg.norm(g_perp, 2), rtol=1e-13)
        np.testing.assert_allclose(lc.transversal_leak(o.F, o.T, o.tau),
                                   np.linalg.norm(M12, 2), rtol=1e-12)
        Sx = lc.kkl_error_covariance(o.F, o.G, o.T, o.tau, A, C, Q, R)
        # the reference covariance in eps coordinates (needs neither T, N nor F)
        Sx_ref = kron_lyap(B, eps_noise_intensity(K, g_perp, Q, R))[:2, :2]
        np.testing.assert_allclose(Sx, Sx_ref, rtol=0, atol=1e-12 * np.abs(Sx_ref).max())
        assert np.linalg.eigvalsh(Sx_ref - S)[0] > -1e-12  # Kalman optimality
        ratios.append(np.trace(Sx) / np.trace(S) - 1)
        ratios_ref.append(np.trace(Sx_ref) / np.trace(S) - 1)
        # only one of the two transversal parts: no leak, exactly S. With M12 = 0, eps_1
        # obeys the optimal error equation alone; with g_perp = 0, eps_2' = M22 eps_2 is not
        # driven, so eps_2 = 0 in steady state.
        for gp, m12 in ((g_perp, None), (None, M12)):
            o2 = lc.lifted_observer(A, C, K, T, M22=M22, g_perp=gp, M12=m12)
            np.testing.assert_allclose(
                lc.kkl_error_covariance(o2.F, o2.G, o2.T, o2.tau, A, C, Q, R), S,
                rtol=0, atol=1e-12 * np.abs(S).max())
    # both parts together leak measurement noise into xhat: strictly above S
    assert min(ratios_ref) > 1e-4 and max(ratios_ref) > 0.1, ratios_ref
    np.testing.assert_allclose(ratios, ratios_ref, rtol=1e-10)


def test_heuristic_converse_trace_above_kalman():
    """Heuristic (F, G) on the VdP linearization A = [[0, 1], [-1, 1]], C = [1, 0].

    F = T (A - Psi C) T^-1 fixes Psi by its spectrum (single output): tr(A - Psi C) = 1 - psi1
    and det(A - Psi C) = 1 - psi1 + psi2, so psi1 = 1 - tr F, psi2 = det F - tr F. The default
    poles: 'diagonal' -omega (1, 2); 'bessel' omega (-3/2 +- j sqrt3/2) / w_c, the roots of
    s^2 + 3 s + 3 scaled to a -3 dB frequency of 1 (w_c^2 = 3 (sqrt5 - 1) / 2)."""
    A, C, Q, R = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]]), np.eye(2), 1.0
    S = sla.solve_continuous_are(A.T, C.T, Q, np.eye(1))
    wc = np.sqrt(3.0 * (np.sqrt(5.0) - 1.0) / 2.0)
    bessel = np.array([-1.5 + 0.5j * np.sqrt(3.0), -1.5 - 0.5j * np.sqrt(3.0)]) / wc
    for kind in ("bessel", "diagonal"):
        for omega in (0.5, 1.0, 3.0):
            poles = omega * bessel if kind == "bessel" else -omega * np.array([1.0, 2.0])
            F, G = lc.heuristic_observer(2, 1, kind=kind, omega=omega, seed=2)
            np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(F)),
                                       np.sort_complex(poles), rtol=1e-14)
            T = lc.solve_kkl_sylvester(F, G, A, C)
            np.testing.assert_allclose(T, kron_sylvester(F, A, G @ C), rtol=0,
                                       atol=1e-13 * np.abs(T).max())
            Psi = np.linalg.solve(T, G)
            trF, detF = np.trace(F), np.linalg.det(F)
            np.testing.assert_allclose(Psi, [[1.0 - trF], [detF - trF]], rtol=1e-12)
            Sig = lc.observer_error_covariance(A, C, Q, R, Psi)
            np.testing.assert_allclose(Sig, kron_lyap(A - Psi @ C, Q + Psi @ Psi.T), rtol=1e-12)
            # nz = nx: the KKL latent covariance maps to the same Sigma_Psi
            np.testing.assert_allclose(
                lc.kkl_error_covariance(F, G, T, np.linalg.inv(T), A, C, Q, R), Sig,
                rtol=1e-12)
            assert np.trace(Sig) > np.trace(S) * (1 + 1e-6)
            assert np.linalg.eigvalsh(Sig - S)[0] > -1e-12 * np.abs(S).max()
            res = lc.check(A, C, Q, R, F=F, G=G)
            assert res.mode == "heuristic"
            assert sorted(res.failed) == sorted(["psi_equals_K_opt", "F_T_equals_T_A_KC",
                                                 "spectrum_F_contains_A_KC",
                                                 "covariance_equals_S"])
            np.testing.assert_allclose(res.diagnostics["trace_ratio_Sigma_over_S"],
                                       np.trace(Sig) / np.trace(S), rtol=1e-12)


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
    np.testing.assert_allclose(F, T @ (A - are.K_opt @ C) @ np.linalg.inv(T), rtol=0,
                               atol=1e-13 * np.abs(F).max())
    np.testing.assert_allclose(G, T @ are.K_opt, rtol=1e-14)
    o = lc.lifted_observer(A, C, are.K_opt, T)
    np.testing.assert_allclose(F, o.F, rtol=0, atol=1e-13 * np.abs(F).max())
    np.testing.assert_allclose(G, o.G, rtol=0, atol=1e-14 * np.abs(G).max())
    M = lc.poles_to_real_matrix([-1.0, -2 + 3j, -2 - 3j])
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(M)),
                               np.sort_complex([-1.0, -2 + 3j, -2 - 3j]), atol=1e-13)
    s = np.linalg.svd(lc.random_well_conditioned(5, 3, seed=1, cond=7.0), compute_uv=False)
    np.testing.assert_allclose(s[0] / s[-1], 7.0, rtol=1e-12)
    np.testing.assert_array_equal(lc.random_well_conditioned(4, seed=3),
                                  lc.random_well_conditioned(4, seed=3))
