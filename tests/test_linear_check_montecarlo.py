"""Monte-Carlo confirmation of S (matched) and Sigma_Psi (heuristic) on a 2-state plant."""

import numpy as np

import linear_check as lc


def test_monte_carlo_matches_theory():
    A, C = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]])
    Q, R = np.eye(2), np.array([[1.0]])
    are = lc.solve_filter_are(A, C, Q, R)
    matched = lc.lifted_observer(A, C, are.K_opt, lc.random_well_conditioned(2, seed=0))
    Fh, Gh = lc.heuristic_observer(2, 1, kind="bessel", omega=2.0, seed=0)
    Th = lc.solve_kkl_sylvester(Fh, Gh, A, C)
    tau_h = np.linalg.inv(Th)
    Sig_h = lc.observer_error_covariance(A, C, Q, R, tau_h @ Gh)
    assert np.trace(Sig_h) > 1.5 * np.trace(are.S)  # clearly distinguishable
    kw = dict(n_traj=1500, t_final=20.0, dt=0.01, burn_in=5.0, seed=0)
    out = lc.simulate_error_covariances(
        A, C, Q, R, {"matched": (matched.F, matched.G, matched.tau), "heuristic": (Fh, Gh, tau_h)},
        **kw)
    emp_m, emp_h = out["matched"]["cov"], out["heuristic"]["cov"]
    assert out["matched"]["n_samples"] == 1500 * 1500
    # within a few percent (statistical error ~1 % here)
    assert abs(np.trace(emp_m) / np.trace(are.S) - 1) < 0.03
    assert np.linalg.norm(emp_m - are.S) / np.linalg.norm(are.S) < 0.05
    assert abs(np.trace(emp_h) / np.trace(Sig_h) - 1) < 0.03
    assert np.linalg.norm(emp_h - Sig_h) / np.linalg.norm(Sig_h) < 0.05
    # the heuristic one is NOT at S
    assert np.trace(emp_h) / np.trace(are.S) > 1.4
    # determinism: same seed, same numbers
    again = lc.simulate_error_covariances(A, C, Q, R, {"m": (matched.F, matched.G, matched.tau)},
                                          **dict(kw, n_traj=50, t_final=6.0))
    again2 = lc.simulate_error_covariances(A, C, Q, R, {"m": (matched.F, matched.G, matched.tau)},
                                           **dict(kw, n_traj=50, t_final=6.0))
    np.testing.assert_array_equal(again["m"]["cov"], again2["m"]["cov"])


def test_monte_carlo_lifted_leak():
    """nz = 4 with transversal injection and coupling: empirical covariance follows
    tau Sigma_e tau^T, above S."""
    A, C = np.array([[0.0, 1.0], [-1.0, 1.0]]), np.array([[1.0, 0.0]])
    Q, R = np.eye(2), np.array([[1.0]])
    are = lc.solve_filter_are(A, C, Q, R)
    g, M12 = lc.random_transversal(4, 2, 1, seed=3)
    o = lc.lifted_observer(A, C, are.K_opt, lc.random_well_conditioned(4, 2, seed=0),
                           M22=-3 * np.eye(2), g_perp=g, M12=M12)
    Sx = lc.kkl_error_covariance(o.F, o.G, o.T, o.tau, A, C, Q, R)
    out = lc.simulate_error_covariances(A, C, Q, R, {"leak": (o.F, o.G, o.tau)}, n_traj=1500,
                                        t_final=20.0, dt=0.01, burn_in=5.0, seed=1)
    emp = out["leak"]["cov"]
    assert abs(np.trace(emp) / np.trace(Sx) - 1) < 0.04
    assert np.trace(emp) > 1.15 * np.trace(are.S)
