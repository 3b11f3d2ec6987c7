"""Checks of the characteristics oracle (kkl_casadi.riccati.oracle) against closed forms."""

import numpy as np
import pytest
import scipy.linalg

from kkl_casadi import systems
from kkl_casadi.riccati import (are_residual_floor, equilibrium_info,
                                exact_info_inv, info_inv_along_characteristic,
                                is_detectable)
from kkl_casadi.errors import ConfigError, DataError, KKLError
from kkl_casadi.weights import check_weights

# an unstable focus: every backward trajectory runs into 0, every characteristic starts there
A_UNST = np.array([[0.3, 1.0], [-1.0, 0.2]])
C_UNST = np.array([[1.0, 0.0]])


def test_equilibrium_are_solves_the_are():
    # the one ARE path (linear_check, at an equilibrium) against the ARE itself
    Q, R = np.diag([1.0, 2.0]), np.array([[0.5]])
    sys_ = systems.linear(A_UNST, C_UNST, domain=([-2, -2], [2, 2]))
    S = equilibrium_info(sys_, [0.0, 0.0], Q, R).S
    res = A_UNST @ S + S @ A_UNST.T + Q - S @ C_UNST.T @ np.linalg.solve(R, C_UNST) @ S
    assert np.abs(res).max() < 1e-11
    # stabilizing: A - S C' R^-1 C Hurwitz
    assert np.linalg.eigvals(A_UNST - S @ C_UNST.T @ np.linalg.solve(R, C_UNST)).real.max() < 0


def test_linear_system_gives_constant_S():
    sys_ = systems.linear(A_UNST, C_UNST, domain=([-2, -2], [2, 2]))
    Q, R = np.eye(2), 0.3
    S = scipy.linalg.solve_continuous_are(A_UNST.T, C_UNST.T, Q, np.array([[R]]))
    pts = np.array([[1.0, 0.5], [-1.5, 1.2], [0.3, -1.7]])
    Pi = exact_info_inv(sys_, pts, Q, R)
    for P in Pi:
        assert np.abs(P - S).max() < 1e-9 * np.abs(S).max()


def test_riccati_flow_forgets_start_and_vdp_at_zero_is_S():
    vdp = systems.van_der_pol()
    Q, R = np.eye(2), 1.0
    eq = equilibrium_info(vdp, [0.0, 0.0], Q, R)
    assert eq.detectable and eq.S is not None
    # the ARE solution quoted in the issue for VdP, Q = I, R = 1
    assert np.allclose(eq.S, [[2.8612, 3.5933], [3.5933, 9.5490]], atol=1e-4)
    # a point very close to 0: the characteristic is short, the value ≈ S
    P_near, info = info_inv_along_characteristic(vdp, [1e-3, 0.0], Q, R, radius=1e-5)
    assert np.linalg.norm(P_near - eq.S) / np.linalg.norm(eq.S) < 5e-3
    # insensitive to where the backward integration stops
    P, info = info_inv_along_characteristic(vdp, [0.5, 0.0], Q, R, check_radius=True)
    assert info["radius_delta"] < 1e-8
    assert info["T"] > 5
    # and it satisfies the PDRE: L_f Π by finite differences along f equals the Riccati rhs
    x = np.array([0.5, 0.0])
    f = np.asarray(vdp.f(x), float).ravel()
    h = 1e-4
    Pp, _ = info_inv_along_characteristic(vdp, x + h * f, Q, R)
    Pm, _ = info_inv_along_characteristic(vdp, x - h * f, Q, R)
    LfP = (Pp - Pm) / (2 * h)
    A = np.asarray(vdp.A(x), float)
    C = np.asarray(vdp.C(x), float)
    rhs = A @ P + P @ A.T + Q - P @ C.T @ C @ P
    assert np.abs(LfP - rhs).max() < 1e-6 * np.abs(rhs).max() + 1e-7


def test_outside_region_of_repulsion_refused():
    vdp = systems.van_der_pol()
    with pytest.raises(DataError):  # outside the limit cycle: the characteristic comes from far
        info_inv_along_characteristic(vdp, [2.4, 3.4], np.eye(2), 1.0, t_max=50)


def test_duffing_not_detectable():
    duff = systems.reverse_duffing()
    eq = equilibrium_info(duff, [0.0, 0.0], np.eye(2), 1.0)
    assert not eq.detectable and eq.S is None and "not detectable" in eq.note
    ok, _ = is_detectable(*duff.linearize(np.zeros(2)))
    assert not ok
    with pytest.raises(KKLError):
        info_inv_along_characteristic(duff, [0.5, 0.5], np.eye(2), 1.0)


@pytest.mark.parametrize("R", [1.0, 1e-2, 3.0])
def test_are_residual_floor_closed_form(R):
    """Reverse Duffing at 0: A₀ = [[0, 0], [−1, 0]], C₀ = [1, 0], Q = I. With Π = [[a, b], [b, c]]
    and u = 1 + b/R the ARE residual is [[1 − a²/R, −a u], [−a u, 1 + R − R u²]] (c drops out);
    minimising over u² gives ‖·‖²_F = 1 + 2a², so the floor is 1/‖Q‖²_F = 1/2 for every R
    (at a = 0).  A detectable pair has floor 0 (the ARE solution)."""
    A0, C0 = (np.asarray(M, float) for M in systems.reverse_duffing().linearize(np.zeros(2)))
    assert np.allclose(A0, [[0.0, 0.0], [-1.0, 0.0]]) and np.allclose(C0, [[1.0, 0.0]])
    fl = are_residual_floor(A0, C0, np.eye(2), np.array([[R]]))
    assert abs(fl - 0.5) < 1e-10
    # the closed-form residual at a few Π is never below the floor and reaches it at a = 0
    for a, b, c in [(0.0, R * (np.sqrt(1 + 1 / R) - 1), 5.0), (0.3, 0.1, -2.0), (1.0, 0.0, 1.0)]:
        Pi = np.array([[a, b], [b, c]])
        E = A0 @ Pi + Pi @ A0.T + np.eye(2) - Pi @ C0.T @ C0 @ Pi / R
        assert np.sum(E * E) / 2 >= fl - 1e-12
    Pi0 = np.array([[0.0, R * (np.sqrt(1 + 1 / R) - 1)], [R * (np.sqrt(1 + 1 / R) - 1), 7.0]])
    E0 = A0 @ Pi0 + Pi0 @ A0.T + np.eye(2) - Pi0 @ C0.T @ C0 @ Pi0 / R
    assert abs(np.sum(E0 * E0) / 2 - 0.5) < 1e-12
    eq = equilibrium_info(systems.reverse_duffing(), [0.0, 0.0], np.eye(2), R)
    assert abs(eq.extra["are_residual_floor"] - 0.5) < 1e-10 and "0.5" in eq.note
    assert are_residual_floor(A_UNST, C_UNST, np.eye(2), np.eye(1)) < 1e-20


def test_weights_validated():
    with pytest.raises(ConfigError):
        check_weights(np.eye(2), 0.0, 2, 1)          # R not PD
    with pytest.raises(ConfigError):
        check_weights(-np.eye(2), 1.0, 2, 1)         # Q not PSD
    with pytest.raises(ConfigError):
        check_weights(np.ones((3, 3)), 1.0, 2, 1)    # shape
    with pytest.raises(ConfigError):
        check_weights([[1, 2], [0, 1]], 1.0, 2, 1)   # not symmetric
    Q, R = check_weights(0.0, 2.0, 2, 1)             # Q = 0 is PSD
    assert np.array_equal(Q, np.zeros((2, 2))) and R[0, 0] == 2.0
    with pytest.raises(DataError):
        equilibrium_info(systems.van_der_pol(), [1.0, 1.0], np.eye(2), 1.0)  # not an equilibrium


def test_forgetting_oracle_is_the_are_on_a_linear_plant():
    from kkl_casadi.riccati.oracle import info_inv_by_forgetting
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.diag([1.0, 0.5]), np.array([[0.5]])
    S = scipy.linalg.solve_continuous_are(A.T, C.T, Q, R)
    x_end, Pi, spread = info_inv_by_forgetting(systems.linear(A, C), [1.0, 0.5], Q, R,
                                             T=30.0)
    np.testing.assert_allclose(Pi, S, rtol=0, atol=1e-10)
    assert spread < 1e-10


def test_forgetting_oracle_agrees_with_the_characteristics_oracle_on_van_der_pol():
    # two independent constructions of Π(x): backward to the equilibrium then forward from
    # its ARE solution, and forward from two far-apart starts until both forget them
    from kkl_casadi.riccati.oracle import info_inv_by_forgetting, info_inv_along_characteristic
    vdp = systems.van_der_pol()
    x_end, Pi, spread = info_inv_by_forgetting(vdp, [0.3, -0.2], 1.0, 1.0, T=25.0)
    assert spread < 1e-8
    ref, _ = info_inv_along_characteristic(vdp, x_end, 1.0, 1.0)
    np.testing.assert_allclose(Pi, ref, rtol=1e-7)


def test_forgetting_oracle_forgets_on_a_chaotic_plant():
    """On Lorenz two copies of x(t) integrated apart separate within 30 s (their rounding
    grows at the largest Lyapunov exponent, about 0.9 /s); the flows share one trajectory, so
    what their gap measures is the Riccati flow's forgetting.  Over 12 s (where two copies of
    x(t) still agree) a second pair of starts gives the same Π at the same end state."""
    from kkl_casadi.riccati.oracle import info_inv_by_forgetting
    lorenz = systems.lorenz()
    Q, R = np.eye(3), 1e-2
    _, _, spread = info_inv_by_forgetting(lorenz, [1.0, 2.0, 20.0], Q, R, T=30.0)
    assert spread < 1e-9
    x_a, Pi_a, _ = info_inv_by_forgetting(lorenz, [1.0, 2.0, 20.0], Q, R, T=12.0)
    x_b, Pi_b, _ = info_inv_by_forgetting(lorenz, [1.0, 2.0, 20.0], Q, R, T=12.0,
                                          scales=(1.0, 3.0))
    np.testing.assert_allclose(x_b, x_a, rtol=0, atol=1e-6)
    np.testing.assert_allclose(Pi_b, Pi_a, rtol=1e-6)
