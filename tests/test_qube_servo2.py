"""The Quanser Qube-Servo 2 of the shipped recordings: the model, its names, and the data."""

import math

import numpy as np
import pytest

from kkl_casadi import datasets, systems
from kkl_casadi.errors import ConfigError, SystemDefinitionError


@pytest.mark.parametrize("name, ny", [("qube_servo2", 2), ("qube_servo2_theta", 1)])
def test_catalogue_plants_and_their_names(name, ny):
    s = systems.get_system(name)
    assert (s.nx, s.ny, s.name) == (4, ny, name)
    assert s.state_names == ("theta", "alpha", "theta_dot", "alpha_dot")
    assert s.output_names == ("theta", "alpha")[:ny]
    x = np.array([0.3, 2.0, -1.0, 4.0])
    assert np.allclose(np.array(s.h(x)).ravel(), x[:ny])


def test_hanging_rest_has_the_identified_eigenvalues():
    """The source's identification on this hardware: eigenvalues −1.10 ± 15.95j, −2.19 and 0
    at the hanging rest (independent numbers, from the data's documentation)."""
    s = systems.qube_servo2()
    rest = np.array([0.0, math.pi, 0.0, 0.0])
    assert np.allclose(np.array(s.f(rest)).ravel(), 0.0, atol=1e-12)
    ev = np.linalg.eigvals(np.array(s.A(rest)))
    ev = ev[np.argsort(ev.real)]
    np.testing.assert_allclose(sorted(ev.real), [-2.19, -1.10, -1.10, 0.0], atol=6e-3)
    np.testing.assert_allclose(sorted(np.abs(ev.imag)), [0.0, 0.0, 15.95, 15.95], atol=6e-3)
    # upright (α = 0) is unstable: one eigenvalue in the right half-plane
    up = np.linalg.eigvals(np.array(s.A(np.zeros(4))))
    assert np.sum(up.real > 1.0) == 1


def test_model_conserves_energy_without_damping_and_motor():
    """With the damping and the motor constant set to 0 the pendulum on its arm is a
    conservative system: RK4 of the model keeps the Lagrangian energy constant."""
    p = systems.catalogue.QUBE_SERVO2
    s = systems.qube_servo2(D_r=0.0, D_p=0.0, k_m=0.0)
    m_p, L_p, m_r, L_r, g = p["m_p"], p["L_p"], p["m_r"], p["L_r"], p["g"]
    J_p, J_r = m_p * L_p ** 2 / 12, m_r * L_r ** 2 / 12

    def energy(x):
        _, al, thd, ald = x
        # the Furuta pendulum's Lagrangian: the arm (inertia J_r) with the pendulum's mass at
        # its tip, the pendulum about its centre of mass at L_p/2; α = 0 upright
        T = 0.5 * (J_r + m_p * L_r ** 2 + (m_p * L_p ** 2 / 4) * math.sin(al) ** 2) * thd ** 2 \
            + 0.5 * (J_p + m_p * L_p ** 2 / 4) * ald ** 2 \
            - 0.5 * m_p * L_r * L_p * math.cos(al) * thd * ald
        V = m_p * g * (L_p / 2) * math.cos(al)
        return T + V

    x = np.array([0.1, 2.5, 1.0, -3.0])
    e0, dt = energy(x), 1e-4
    for _ in range(5000):
        k1 = np.array(s.f(x)).ravel()
        k2 = np.array(s.f(x + dt / 2 * k1)).ravel()
        k3 = np.array(s.f(x + dt / 2 * k2)).ravel()
        k4 = np.array(s.f(x + dt * k3)).ravel()
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(energy(x) - e0) < 1e-8 * max(1.0, abs(e0)), (energy(x), e0)
    with pytest.raises(SystemDefinitionError, match="unknown Qube-Servo 2 parameter"):
        systems.qube_servo2(mass=1.0)
    with pytest.raises(SystemDefinitionError, match="measure"):
        systems.qube_servo2("alpha")


def test_recordings_ship_with_their_license_and_read_in_the_model_convention():
    files = datasets.qube_servo2_files()
    assert [f.name for f in files] == [f"qube_free_0{i}.csv" for i in range(1, 9)]
    assert "MIT License" in (datasets.QUBE_SERVO2_DIR / "LICENSE.md").read_text()
    s = systems.qube_servo2()
    lo, hi = s.domain
    for i in range(1, 9):
        r = datasets.qube_servo2_recording(i)
        n = r["time"].size
        assert 2700 < n < 3500 and np.all(np.diff(r["time"]) > 0)
        # α: the encoder's angle up to multiples of 2π, continuous, hanging rest at π at the end
        k = (r["alpha"] - r["alpha_raw"]) / (2 * math.pi)
        assert np.allclose(k, np.round(k), atol=1e-9)
        assert np.max(np.abs(np.diff(r["alpha"]))) < 0.2
        assert abs(r["alpha"][-1] - math.pi) < 0.2
        # the recordings lie in the model's domain
        X = np.stack([r["theta"], r["alpha"], r["theta_dot"], r["alpha_dot"]], 1)
        assert np.all(X >= lo) and np.all(X <= hi), r["name"]
    with pytest.raises(ConfigError, match="1..8"):
        datasets.qube_servo2_recording(9)


def test_state_names_are_checked():
    import casadi as ca
    x = ca.SX.sym("x", 2)
    kw = dict(domain=([-1, -1], [1, 1]))
    s = systems.SymbolicSystem(x, -x, x[0], **kw)
    assert s.state_names == ("x1", "x2") and s.output_names == ("y1",) and s.input_names == ()
    for bad, msg in ((["a"], "must name 2"), (["a", "a"], "distinct"), (["a", "1b"],
                                                                        "identifiers"),
                     ("ab", "sequence of 2 strings")):
        with pytest.raises(SystemDefinitionError, match=msg):
            systems.SymbolicSystem(x, -x, x[0], state_names=bad, **kw)
