"""kkl_casadi.symbolic and kkl_casadi.systems: derived functions, validation, catalogue."""

import math
import sys

import casadi as ca
import numpy as np
import pytest
import torch

from kkl_casadi import SymbolicSystem, systems
from kkl_casadi.errors import SystemDefinitionError


def _vdp_closed_form(x, mu=1.0):
    x1, x2 = x
    return (np.array([x2, mu * (1 - x1 ** 2) * x2 - x1]),
            np.array([[0.0, 1.0], [-2 * mu * x1 * x2 - 1, mu * (1 - x1 ** 2)]]))


def test_van_der_pol_closed_form():
    s = systems.van_der_pol()
    assert (s.nx, s.ny, s.name) == (2, 1, "vdp")
    np.testing.assert_array_equal(s.domain[0], [-2.5, -3.5])
    np.testing.assert_array_equal(s.init_box[1], [2.0, 3.0])
    for x in np.random.default_rng(0).uniform(-2, 2, (10, 2)):
        f, A = _vdp_closed_form(x)
        np.testing.assert_allclose(np.array(s.f(x)).ravel(), f, rtol=1e-15, atol=1e-15)
        np.testing.assert_allclose(np.array(s.A(x)), A, rtol=1e-15, atol=1e-15)
        np.testing.assert_array_equal(np.array(s.C(x)), [[1.0, 0.0]])
    A0, C0 = s.linearize([0, 0])
    np.testing.assert_array_equal(A0, [[0, 1], [-1, 1]])
    np.testing.assert_array_equal(C0, [[1, 0]])


def test_reverse_duffing_and_detectability():
    s = systems.reverse_duffing()
    np.testing.assert_array_equal(s.domain[1], [4.0, 4.0])
    x = np.array([0.3, -1.2])
    np.testing.assert_allclose(np.array(s.f(x)).ravel(), [x[1] ** 3, -x[0]], rtol=1e-15)
    eqs = s.equilibria()
    assert len(eqs) == 1 and np.all(eqs[0] == 0)
    # linearization at 0: A = [[0, 0], [-1, 0]], C = [1, 0]: x2 is invisible -> not detectable
    assert not s.is_detectable_at([0, 0])
    assert systems.van_der_pol().is_detectable_at([0, 0])


def test_lie_derivatives_closed_form():
    """VdP: L_f h = x2, L_f² h = (1 − x1²)x2 − x1."""
    s = systems.van_der_pol()
    x = np.array([0.7, -1.3])
    L1 = float(s.lie_derivative(order=1)(x))
    L2 = float(s.lie_derivative(order=2)(x))
    L3 = float(s.lie_derivative(order=3)(x))
    assert L1 == x[1]
    assert abs(L2 - ((1 - x[0] ** 2) * x[1] - x[0])) <= 1e-15
    # L3 = d/dt[(1 - x1²)x2 - x1] = -2x1x2·x2 + (1 - x1²)ẋ2 - x2
    x2dot = (1 - x[0] ** 2) * x[1] - x[0]
    assert abs(L3 - (-2 * x[0] * x[1] ** 2 + (1 - x[0] ** 2) * x2dot - x[1])) <= 1e-14
    O = np.array(s.observability_map()(x)).ravel()
    np.testing.assert_allclose(O, [x[0], x[1]], rtol=0)
    np.testing.assert_array_equal(np.array(s.observability_jacobian()(x)), np.eye(2))


def test_lie_derivative_of_matrix_vs_finite_difference():
    s = systems.lorenz()
    M = ca.vertcat(ca.horzcat(s.x[0] * s.x[1], ca.sin(s.x[2])),
                   ca.horzcat(ca.exp(0.1 * s.x[0]), s.x[2] ** 2))
    Mf = ca.Function("M", [s.x], [M])
    LfM = s.lie_derivative_matrix(Mf)
    x = np.array([1.0, -2.0, 20.0])
    f = np.array(s.f(x)).ravel()
    eps = 1e-6
    fd = (np.array(Mf(x + eps * f)) - np.array(Mf(x - eps * f))) / (2 * eps)
    np.testing.assert_allclose(np.array(LfM(x)), fd, rtol=1e-7, atol=1e-6)


def test_lorenz_equilibria_closed_form():
    s = systems.lorenz()
    beta = 8.0 / 3.0
    r = np.sqrt(beta * 27.0)
    eqs = s.equilibria()
    want = [np.zeros(3), np.array([-r, -r, 27.0]), np.array([r, r, 27.0])]
    assert len(eqs) == 3
    for e in want:
        assert min(np.linalg.norm(e - q) for q in eqs) < 1e-10


def test_linear_system_and_to_torch():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((3, 3))
    C = rng.standard_normal((2, 3))
    s = systems.linear(A, C)
    ts = s.to_torch()
    assert s.to_torch() is ts  # cached
    X = torch.tensor(rng.standard_normal((7, 3)))
    torch.testing.assert_close(ts.f(X), X @ torch.tensor(A).T, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(ts.h(X), X @ torch.tensor(C).T, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(ts.A(X), torch.tensor(A).expand(7, 3, 3), rtol=0, atol=0)
    torch.testing.assert_close(ts.C(X), torch.tensor(C).expand(7, 2, 3), rtol=0, atol=0)


def test_three_state_systems_export():
    for s in (systems.lorenz(), systems.rossler()):
        ts = s.to_torch()
        X = torch.tensor(np.random.default_rng(0).uniform(*s.domain, (5, 3)))
        ref = np.stack([np.array(s.f(x)).ravel() for x in X.numpy()])
        np.testing.assert_allclose(ts.f(X).numpy(), ref, rtol=1e-14)
        assert ts.A(X).shape == (5, 3, 3) and ts.C(X).shape == (5, 1, 3)


def test_fingerprint_identifies_the_model():
    assert systems.van_der_pol().fingerprint == systems.van_der_pol().fingerprint
    assert systems.van_der_pol().fingerprint != systems.van_der_pol(mu=2.0).fingerprint
    assert systems.van_der_pol().fingerprint != systems.reverse_duffing().fingerprint


@pytest.mark.parametrize("bad, match", [
    (lambda x: dict(x=ca.MX.sym("x", 2)), "casadi.SX"),
    (lambda x: dict(x=ca.SX.sym("x", 2, 2)), "column"),
    (lambda x: dict(x=2 * x), "pure symbols"),
    (lambda x: dict(f=x[0]), "2 entries"),
    (lambda x: dict(f=x * ca.SX.sym("p")), "not state components"),
    (lambda x: dict(h=ca.SX.sym("q") * x[0]), "not state components"),
    (lambda x: dict(domain=([-1, -1], [1])), "length nx"),
    (lambda x: dict(domain=([1, -1], [-1, 1])), "lower < upper"),
    (lambda x: dict(domain=([-np.inf, -1], [1, 1])), "finite"),
    (lambda x: dict(domain=5), "pair"),
    (lambda x: dict(name=""), "name"),
    (lambda x: dict(f="x"), "casadi.SX"),
    (lambda x: dict(weights={"S": 1.0}), "keys 'Q' and/or 'R'"),
    (lambda x: dict(weights={"R": 0.0}), "weights: .*positive definite"),
    (lambda x: dict(weights={"Q": np.eye(3)}), "weights: .*2x2"),
    (lambda x: dict(stage2_options=[("iters", 5)]), "stage2_options must be a dict"),
    (lambda x: dict(stage2_options={"iterations": 5}), "unknown stage-2 options .*iterations"),
    (lambda x: dict(stage2_options={"traj_fraction": 2.0}), "stage2_options: traj_fraction"),
    (lambda x: dict(stage1_options=[("epochs", 5)]), "stage1_options must be a dict"),
    (lambda x: dict(stage1_options={"iters": 5}), "unknown stage-1 options .*iters"),
    (lambda x: dict(stage1_options={"traj_horizon": -1.0}), "stage1_options: traj_horizon"),
    (lambda x: dict(u=ca.SX.sym("u"), input_domain=([-1], [1]),
                    stage2_options={"traj_fraction": 0.5}), "needs an autonomous system"),
    (lambda x: dict(u=ca.SX.sym("u"), input_domain=([-1], [1]),
                    stage1_options={"traj_fraction": 0.5}),
     "stage1_options: traj_fraction > 0 needs an autonomous system"),
])
def test_bad_definitions_are_refused(bad, match):
    x = ca.SX.sym("x", 2)
    kw = dict(x=x, f=ca.vertcat(x[1], -x[0]), h=x[0], domain=([-1, -1], [1, 1]), name="osc")
    kw.update(bad(x))
    with pytest.raises(SystemDefinitionError, match=match):
        SymbolicSystem(kw.pop("x"), kw.pop("f"), kw.pop("h"), **kw)


def test_plant_default_weights():
    from kkl_casadi.weights import plant_weights
    lor = systems.lorenz()
    np.testing.assert_array_equal(lor.weights["R"], [[0.01]])
    np.testing.assert_array_equal(lor.weights["Q"], np.eye(3))
    np.testing.assert_array_equal(plant_weights(lor)[1], [[0.01]])
    np.testing.assert_array_equal(plant_weights(lor, R=2.0)[1], [[2.0]])   # the user's wins
    np.testing.assert_array_equal(plant_weights(lor, Q=[1, 2, 3])[0], np.diag([1.0, 2, 3]))
    vdp = systems.van_der_pol()
    np.testing.assert_array_equal(plant_weights(vdp)[0], np.eye(2))
    np.testing.assert_array_equal(plant_weights(vdp)[1], [[1.0]])
    tank = systems.get_system("quadtank_pumps")
    x = ca.SX.sym("x", 2)
    own = SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0], domain=([-1, -1], [1, 1]),
                         weights={"Q": [0.5, 2.0]})
    np.testing.assert_array_equal(plant_weights(own)[0], np.diag([0.5, 2.0]))
    np.testing.assert_array_equal(plant_weights(own)[1], [[1.0]])
    frozen = SymbolicSystem(tank.x, tank.f_expr, tank.h_expr, u=tank.u,
                            input_domain=tank.input_domain, domain=tank.domain,
                            weights={"R": 0.3}).frozen([3.0, 3.0])
    np.testing.assert_array_equal(frozen.weights["R"], 0.3 * np.eye(2))


def test_get_system_resolves_names_and_user_functions(tmp_path, monkeypatch):
    assert systems.get_system("vdp").name == "vdp"
    assert systems.get_system("duffing").name == "duffing"
    with pytest.raises(SystemDefinitionError, match="unknown system"):
        systems.get_system("nope")
    mod = tmp_path / "my_plant.py"
    mod.write_text(
        "import casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
        "def pendulum():\n    x = ca.SX.sym('x', 2)\n"
        "    return SymbolicSystem(x, ca.vertcat(x[1], -ca.sin(x[0])), x[0],\n"
        "                          domain=([-3, -3], [3, 3]), name='pendulum')\n"
        "def not_a_system():\n    return 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert systems.get_system("my_plant:pendulum").name == "pendulum"
    with pytest.raises(SystemDefinitionError, match="not a kkl_casadi.SymbolicSystem"):
        systems.get_system("my_plant:not_a_system")
    with pytest.raises(SystemDefinitionError, match="no callable"):
        systems.get_system("my_plant:missing")
    with pytest.raises(SystemDefinitionError, match="cannot import"):
        systems.get_system("no_such_module_xyz:f")


def test_user_module_found_in_the_current_folder(tmp_path, monkeypatch):
    # the installed `kkl-casadi` script does not put the current folder on sys.path
    (tmp_path / "my_cwd_plants.py").write_text(
        "import casadi as ca\nfrom kkl_casadi import SymbolicSystem\n"
        "def pend():\n    x = ca.SX.sym('x', 2)\n"
        "    return SymbolicSystem(x, ca.vertcat(x[1], -ca.sin(x[0])), x[0],\n"
        "                          domain=([-3, -3], [3, 3]), name='pend')\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    from kkl_casadi.systems import get_system
    s = get_system("my_cwd_plants:pend")
    assert s.name == "pend" and s.nx == 2
    assert float(s.f([0.5, 0.0])[1]) == -math.sin(0.5)


# ---------------------------------------------------------------- observability refusal
def _box2(r=1.0):
    return ([-r, -r], [r, r])


def test_output_without_state_is_refused():
    x = ca.SX.sym("x", 2)
    sysm = SymbolicSystem(x, ca.vertcat(x[1], -x[0]), ca.SX(1.0), domain=_box2())
    with pytest.raises(SystemDefinitionError, match="does not depend on the state"):
        sysm.check_observability()


def test_unobservable_everywhere_is_refused():
    # ẋ = −x, y = x₂: x₁ never reaches y (∂O/∂x = [[0, 1], [0, −1], ...], rank 1 everywhere)
    x = ca.SX.sym("x", 2)
    sysm = SymbolicSystem(x, -x, x[1], domain=_box2())
    with pytest.raises(SystemDefinitionError, match=r"rank ∂O/∂x ≤ 1 < nx = 2"):
        sysm.check_observability(n_points=16)
    lin = systems.linear([[0.0, 1.0], [-1.0, 0.0]], [[1.0, 0.0]])
    assert lin.check_observability(n_points=8).rank_min == 2


def test_observability_ratio_closed_form_on_a_cubic_output():
    # ẋ₁ = x₂, ẋ₂ = −x₁, y = x₁³: ∂O/∂x = [[3x₁², 0], [6x₁x₂, 3x₁²]] (O = [h, L_f h]),
    # scaled by the half-widths w = (2, 1)
    x = ca.SX.sym("x", 2)
    lo, hi = np.array([-2.0, -1.0]), np.array([2.0, 1.0])
    sysm = SymbolicSystem(x, ca.vertcat(x[1], -x[0]), x[0] ** 3, domain=(lo, hi))
    chk = sysm.check_observability(n_points=64, seed=3)
    pts = lo + (hi - lo) * np.random.default_rng(3).random((64, 2))
    ratios = []
    for x1, x2 in pts:
        J = np.array([[3 * x1 ** 2, 0.0], [6 * x1 * x2, 3 * x1 ** 2]]) * np.array([2.0, 1.0])
        s = np.linalg.svd(J, compute_uv=False)
        ratios.append(s[-1] / s[0])
    assert chk.order == 1 and chk.rank_min == 2 and chk.full_rank_share == 1.0
    assert chk.sigma_ratio_min == pytest.approx(min(ratios), rel=1e-10)
    assert chk.sigma_ratio_median == pytest.approx(float(np.median(ratios)), rel=1e-10)
    assert (chk.sigma_ratio_min < 1e-4) == bool(chk.warnings)


def test_linear_oscillator_is_perfectly_conditioned():
    # O = [x₁, x₂] on a square box: ∂O/∂x · diag(w) = w I, ratio exactly 1, no warning
    chk = systems.linear([[0.0, 1.0], [-1.0, 0.0]], [[1.0, 0.0]]).check_observability(n_points=8)
    assert chk.sigma_ratio_min == pytest.approx(1.0, abs=1e-14)
    assert chk.warnings == ()


# ---------------------------------------------------------------- quadruple tank (nx=4, ny=2)
def test_quadruple_tank_equilibrium_and_jacobian_closed_form():
    from kkl_casadi.systems.catalogue import QUADRUPLE_TANK as P
    from kkl_casadi.systems.catalogue import quadruple_tank
    sysm = quadruple_tank(time_unit=1.0, level_eps=0.0)       # √h itself
    A, a, k, gam, g = P["A"], P["a"], P["k"], P["gamma"], P["g"]
    v1, v2 = P["v"]
    # at rest every tank's outflow equals its inflow: q₃ = (1−γ₂)k₂v₂, q₄ = (1−γ₁)k₁v₁,
    # q₁ = q₃ + γ₁k₁v₁, q₂ = q₄ + γ₂k₂v₂, and h_i = (q_i/a_i)²/(2g)
    q3, q4 = (1 - gam[1]) * k[1] * v2, (1 - gam[0]) * k[0] * v1
    q = np.array([q3 + gam[0] * k[0] * v1, q4 + gam[1] * k[1] * v2, q3, q4])
    h0 = (q / np.array(a)) ** 2 / (2 * g)
    eqs = sysm.equilibria()
    assert len(eqs) == 1
    np.testing.assert_allclose(eqs[0], h0, rtol=1e-12)
    # ∂(a_i √(2 g h_i))/∂h_i = a_i g / √(2 g h_i)
    d = np.array(a) * g / np.sqrt(2 * g * h0)
    Aref = np.diag(-d / np.array(A))
    Aref[0, 2], Aref[1, 3] = d[2] / A[0], d[3] / A[1]
    A0, C0 = sysm.linearize(h0)
    np.testing.assert_allclose(A0, Aref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(C0, P["kc"] * np.eye(4)[:2], rtol=0, atol=0)
    # the time unit scales f only
    A10, _ = quadruple_tank(level_eps=0.0).linearize(h0)
    np.testing.assert_allclose(A10, 10.0 * Aref, rtol=1e-12, atol=1e-15)
    # the default smooth extension of √h moves the model by < ε²/(4h²) relative on the domain
    smooth = quadruple_tank(time_unit=1.0)
    np.testing.assert_allclose(smooth.equilibria()[0], h0, rtol=1e-6)
    lo = smooth.domain[0]
    assert np.all(np.isfinite(np.array(smooth.f(lo - 1.0))))      # defined below h = 0 too


def test_quadruple_tank_linear_oracle_and_observability():
    import control
    import linear_check
    sysm = systems.get_system("quadtank")
    assert (sysm.nx, sysm.ny) == (4, 2)
    h0 = sysm.equilibria()[0]
    Q, R = np.eye(4), np.eye(2)
    res = linear_check.linearize_and_check(sysm, h0, Q, R)
    assert res.passed, res
    A0, C0 = sysm.linearize(h0)
    L, S, _ = control.lqe(A0, np.eye(4), C0, Q, R)
    np.testing.assert_allclose(res.S, S, rtol=1e-9)
    chk = sysm.check_observability(n_points=64)
    assert chk.rank_min == 4 and chk.warnings == ()


# ---------------------------------------------------------------- known inputs u
def _forced_closed_form(x, u, mu=1.0):
    x1, x2 = x
    f = np.array([x2, mu * (1 - x1 ** 2) * x2 - x1 + u[0]])
    A = np.array([[0.0, 1.0], [-2 * mu * x1 * x2 - 1, mu * (1 - x1 ** 2)]])
    return f, A, np.array([[0.0], [1.0]])


def test_forced_system_functions_and_torch_export():
    sysm = systems.get_system("forced_vdp")
    assert (sysm.nx, sysm.ny, sysm.nu) == (2, 1, 1)
    rng = np.random.default_rng(0)
    pts, us = rng.uniform(-2, 2, (12, 2)), rng.uniform(-1, 1, (12, 1))
    ts = sysm.to_torch()
    X, U = torch.as_tensor(pts), torch.as_tensor(us)
    for p, u, ft, At, Bt in zip(pts, us, ts.f(X, U), ts.A(X, U), ts.B(X, U)):
        f, A, B = _forced_closed_form(p, u)
        np.testing.assert_allclose(np.array(sysm.f(p, u)).ravel(), f, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.array(sysm.A(p, u)), A, rtol=0, atol=1e-14)
        np.testing.assert_allclose(np.array(sysm.B(p, u)), B, rtol=0, atol=0)
        np.testing.assert_allclose(np.array(sysm.D(p, u)), [[0.0]], rtol=0, atol=0)
        np.testing.assert_allclose(ft.numpy(), f, rtol=0, atol=1e-14)
        np.testing.assert_allclose(At.numpy(), A, rtol=0, atol=1e-14)
        np.testing.assert_allclose(Bt.numpy(), B, rtol=0, atol=0)
    # the input Jacobian of the driven quadruple tank against a central finite difference
    tank = systems.get_system("quadtank_pumps")
    h, v, e = np.array([12.0, 12.5, 1.7, 1.4]), np.array([3.1, 2.8]), 1e-6
    Bfd = np.stack([(np.array(tank.f(h, v + e * d)) - np.array(tank.f(h, v - e * d))).ravel()
                    / (2 * e) for d in np.eye(2)], 1)
    np.testing.assert_allclose(np.array(tank.B(h, v)), Bfd, rtol=1e-8, atol=1e-12)


def test_frozen_input_is_the_autonomous_system():
    tank = systems.get_system("quadtank_pumps")
    fixed = tank.frozen([3.0, 3.0])
    ref = systems.quadruple_tank()          # the catalogue's constant 3 V pumps
    h = np.array([11.0, 13.0, 1.2, 2.0])
    np.testing.assert_allclose(np.array(fixed.f(h)), np.array(ref.f(h)), rtol=1e-15)
    np.testing.assert_allclose(fixed.equilibria()[0], ref.equilibria()[0], rtol=1e-12)
    with pytest.raises(SystemDefinitionError, match="frozen"):
        tank.equilibria()
    with pytest.raises(SystemDefinitionError, match="frozen"):
        tank.linearize(h)
    assert tank.check_observability(n_points=16).rank_min == 4
    assert tank.fingerprint != systems.quadruple_tank().fingerprint


@pytest.mark.parametrize("kwargs, match", [
    ({"input_domain": ([-1], [1])}, "u is not"),
    ({"u": "u"}, "dense column of casadi.SX symbols"),
    ({"u": "clash", "input_domain": ([-1], [1])}, "share the symbols"),
    ({"u": "ok"}, "needs input_domain"),
    ({"u": "ok", "input_domain": ([-1, -1], [1, 1])}, "length nu=1"),
    ({"u": "ok", "input_domain": ([1], [-1])}, "lower < upper"),
])
def test_bad_inputs_are_refused(kwargs, match):
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    kwargs = dict(kwargs)
    kwargs["u"] = {"ok": u, "clash": ca.SX.sym("x_0", 1), "u": "u"}.get(kwargs.get("u"))
    if kwargs["u"] is None:
        del kwargs["u"]
    with pytest.raises(SystemDefinitionError, match=match):
        SymbolicSystem(x, ca.vertcat(x[1], -x[0] + u[0]) if kwargs.get("u") is u else
                       ca.vertcat(x[1], -x[0]), x[0], domain=([-1, -1], [1, 1]), **kwargs)


def test_a_free_input_symbol_points_to_u():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    with pytest.raises(SystemDefinitionError, match="declare known inputs with u="):
        SymbolicSystem(x, ca.vertcat(x[1], -x[0] + u[0]), x[0], domain=([-1, -1], [1, 1]))


def _chain_rhs(x, n, mu=1.0, kappa=0.5):
    """The coupled Van der Pol chain written out by hand (numpy)."""
    p, v = x[:n], x[n:]
    acc = np.empty(n)
    for i in range(n):
        left = p[i - 1] - p[i] if i > 0 else 0.0
        right = p[i + 1] - p[i] if i < n - 1 else 0.0
        acc[i] = mu * (1 - p[i] ** 2) * v[i] - p[i] + kappa * (left + right)
    return np.concatenate([v, acc])


@pytest.mark.parametrize("n", [1, 3])
def test_vdp_chain_against_its_equations_and_a_finite_difference(n):
    import control

    s = systems.vdp_chain(n)
    assert (s.nx, s.ny, s.name) == (2 * n, 1, f"vdp_chain{n}")
    assert s.state_names[0] == "p1" and s.state_names[n] == "v1"
    rng = np.random.default_rng(n)
    for x in rng.uniform(-2, 2, (5, 2 * n)):
        np.testing.assert_allclose(np.asarray(s.f(x)).ravel(), _chain_rhs(x, n), rtol=1e-14,
                                   atol=1e-14)
        A = np.asarray(s.A(x))   # CasADi's Jacobian against a central difference of its f
        eps = 1e-6
        fd = np.stack([(np.asarray(s.f(x + eps * e)) - np.asarray(s.f(x - eps * e))).ravel()
                       / (2 * eps) for e in np.eye(2 * n)], 1)
        np.testing.assert_allclose(A, fd, rtol=1e-7, atol=1e-7)
    # the linearization at 0 in closed form, [[0, I], [−I + κ L, μ I]] with L the path
    # graph's Laplacian (free ends), and its observability from p_1 (python-control)
    A0, C0 = s.linearize(np.zeros(2 * n))
    lap = -2 * np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
    lap[0, 0] = lap[-1, -1] = -1 if n > 1 else 0
    want = np.block([[np.zeros((n, n)), np.eye(n)], [-np.eye(n) + 0.5 * lap, np.eye(n)]])
    np.testing.assert_allclose(A0, want, rtol=0, atol=1e-15)
    assert np.linalg.matrix_rank(control.obsv(A0, C0)) == 2 * n
    if n == 1:   # one oscillator is Van der Pol itself
        vdp = systems.van_der_pol()
        for x in rng.uniform(-2, 2, (5, 2)):
            np.testing.assert_array_equal(np.asarray(s.f(x)), np.asarray(vdp.f(x)))


def test_vdp_chain_trajectories_stay_in_the_domain_and_its_refusals():
    from scipy.integrate import solve_ivp

    from kkl_casadi.errors import SystemDefinitionError

    for n in (2, 4):
        s = systems.vdp_chain(n)
        lo, hi = (np.asarray(b) for b in s.domain)
        blo, bhi = (np.asarray(b) for b in s.init_box)
        for x0 in np.random.default_rng(7).uniform(blo, bhi, (4, 2 * n)):
            sol = solve_ivp(lambda t, x: _chain_rhs(x, n), (0, 20), x0, rtol=1e-8, atol=1e-8)
            assert sol.success and np.all(sol.y.min(1) > lo) and np.all(sol.y.max(1) < hi)
    ends = systems.vdp_chain(3, measure="ends")
    assert ends.ny == 2 and ends.output_names == ("p1", "p3") and ends.name == "vdp_chain3_ends"
    with pytest.raises(SystemDefinitionError, match="n >= 1"):
        systems.vdp_chain(0)
    with pytest.raises(SystemDefinitionError, match="'first' or 'ends'"):
        systems.vdp_chain(2, measure="last")
