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
])
def test_bad_definitions_are_refused(bad, match):
    x = ca.SX.sym("x", 2)
    kw = dict(x=x, f=ca.vertcat(x[1], -x[0]), h=x[0], domain=([-1, -1], [1, 1]), name="osc")
    kw.update(bad(x))
    with pytest.raises(SystemDefinitionError, match=match):
        SymbolicSystem(kw.pop("x"), kw.pop("f"), kw.pop("h"), **kw)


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
