"""kkl_casadi's UKF checked step by step against an independent implementation (filterpy's
``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints``), issue 39.

Same filter on both sides: the scaled sigma points of Wan & van der Merwe with the same
``alpha, beta, kappa``, the process model ``F`` = one classical RK4 step of the plant's ``f``
over ``dt`` (the known input held over the step), the output ``h``, the discrete weights
``Q_d = Q dt`` and ``R_d = R / dt`` (:func:`discrete_weights`), and the same ``x̂_0``, ``S_0``.
filterpy's side is built only from the plant's CasADi functions through a numpy RK4 written
here, not from kkl_casadi's torch model or its ``rk4_step``.

Order of the steps.  ``UKF.simulate_with_cov`` does, at every sample ``t_k``, the measurement
update with ``y_k`` (and ``u_k``) first, then the time update over ``[t_k, t_{k+1}]`` with
``u_k`` held; it returns ``x̂(t_0) = x̂_0`` and, at index ``k + 1``, the prediction
``x̂(t_{k+1} | y_0 … y_k)`` (and its covariance).  filterpy is therefore called as
``update(y_k)`` then ``predict()`` per sample, starting with an update at ``(x̂_0, S_0)``,
and its prior ``x`` after ``predict`` is compared with index ``k + 1``.  Both redraw the sigma
points from the predicted ``(x̂, S)`` (which holds ``Q_d``) before each measurement update:
filterpy's ``update`` reads ``sigmas_f``, which is set here explicitly from ``(x, P)`` before
every update (the very first one included, since no ``predict`` precedes it), so that the test
does not depend on whether a filterpy version redraws them at the end of ``predict``.

Tolerance.  The two filters perform the same arithmetic in a different order (torch einsum
against Python loops, ``solve`` against an explicit inverse, torch's against SciPy's Cholesky,
the torch translation of ``f`` against CasADi's numeric evaluation), so they agree to rounding:
measured, max |Δ| / (1 + max |x̂|) ≈ 1e-15 for the estimates and the covariances, and ≈ 1e-12
relative entry by entry.  The comparison uses ``rtol = 1e-9`` with ``atol = 1e-9`` times the
size of the quantity (so that entries passing near zero are not held to a bare relative test):
three orders above rounding, and far below a real discrepancy.  The sensitivity test shows
it: changing ``beta`` by 1e-2 (it enters only ``Wc₀``) moves the estimates by ≈ 2e-5 of their
size, swapping the order of prediction and update by ≈ 2e-2, dropping the known input from
the process model by ≈ 0.2; the test asks for more than 1e3 × rtol.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kkl_casadi import systems
from kkl_casadi.evaluation.baselines import UKF, discrete_weights

filterpy_kalman = pytest.importorskip("filterpy.kalman", reason="pip install filterpy "
                                      "(in the test extra) for the UKF reference check")

DT = 0.02
K = 300                     # 6 s: the filter converges from a wrong x̂_0 and keeps tracking
Q = np.array([[0.5, 0.1], [0.1, 2.0]])   # non-diagonal, non-identity: catches transposes
R = np.array([[0.3]])
S0 = np.array([[1.0, 0.2], [0.2, 0.5]])
X0 = np.array([1.5, -0.5])
XHAT0 = np.array([-1.0, 1.0])
SIGMA_V = 0.5               # Test M's measurement noise
RTOL = 1e-9

# (alpha, beta, kappa): the UKF's default (λ = 0) and a spread with a negative Wm₀
SIGMA_PARAMS = [(1.0, 2.0, 0.0), (0.5, 2.0, 1.0)]


def _np_fun(fun, nu):
    """The CasADi function ``fun(x[, u])`` as numpy ``(x, u) -> 1-D array``."""
    if nu:
        return lambda x, u: np.asarray(fun(x, u), dtype=float).ravel()
    return lambda x, u: np.asarray(fun(x), dtype=float).ravel()


def _rk4_np(f, x, u, dt):
    """One classical RK4 step of ``x' = f(x, u)`` with ``u`` held (independent of
    kkl_casadi.integrate)."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt * k1, u)
    k3 = f(x + 0.5 * dt * k2, u)
    k4 = f(x + dt * k3, u)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _data(plant, seed=0):
    """A short noisy measurement sequence y_0 … y_{K-1} of the plant from X0 (and the held
    input u_0 … u_{K-1} for a plant with one)."""
    rng = np.random.default_rng(seed)
    f, h = _np_fun(plant.f, plant.nu), _np_fun(plant.h, plant.nu)
    t = DT * np.arange(K)
    u = (0.6 * np.sin(0.9 * t) + 0.3 * np.sin(2.3 * t + 0.4))[:, None] if plant.nu else None
    x, ys = X0.copy(), []
    for k in range(K):
        uk = None if u is None else u[k]
        ys.append(h(x, uk) + SIGMA_V * rng.standard_normal(plant.ny))
        x = _rk4_np(f, x, uk, DT)
    return np.array(ys), u


def _filterpy_ukf(plant, y, u, alpha, beta, kappa, *, use_input=True, order="update_first"):
    """filterpy's UKF on the same model and weights; returns x̂ (K+1, nx), S (K+1, nx, nx)."""
    f, h = _np_fun(plant.f, plant.nu), _np_fun(plant.h, plant.nu)
    n = plant.nx
    points = filterpy_kalman.MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)
    ukf = filterpy_kalman.UnscentedKalmanFilter(
        dim_x=n, dim_z=plant.ny, dt=DT, points=points,
        fx=lambda x, dt, u=None: _rk4_np(f, x, u, dt), hx=lambda x, u=None: h(x, u))
    Qd, Rd = Q * DT, R / DT
    ukf.x, ukf.P, ukf.Q, ukf.R = XHAT0.copy(), S0.copy(), Qd, Rd
    xs, Ss = [], []
    for k in range(len(y)):
        uk = None if u is None else (u[k] if use_input else np.zeros_like(u[k]))
        if order == "update_first":   # x̂_{k|k}: the update with y_k, recorded, then predict
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
            ukf.update(y[k], u=uk)
            xs.append(ukf.x.copy())
            Ss.append(ukf.P.copy())
            ukf.predict(u=uk)
        else:   # the other convention, prediction first (for the sensitivity test only)
            ukf.predict(u=uk)
            ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)
            ukf.update(y[k], u=uk)
            xs.append(ukf.x.copy())
            Ss.append(ukf.P.copy())
    return np.array(xs), np.array(Ss)


def _ours(plant, y, u, alpha, beta, kappa):
    ukf = UKF(plant, Q=Q, R=R, S0=S0, alpha=alpha, beta=beta, kappa=kappa)
    yt = torch.as_tensor(y, dtype=torch.float64)[None]
    ut = None if u is None else torch.as_tensor(u, dtype=torch.float64)[None]
    xs, Ss = ukf.simulate_with_cov(yt, torch.as_tensor(XHAT0, dtype=torch.float64)[None], DT,
                                   u=ut)
    return xs[0].numpy(), Ss[0].numpy()


def _rel_gap(a, b):
    """max |a − b| / (1 + max |b|): relative to the size of the quantity."""
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


@pytest.fixture(scope="module", params=["vdp", "forced_vdp"])
def case(request):
    plant = systems.get_system(request.param)
    y, u = _data(plant)
    return plant, y, u


def test_discrete_weights_are_the_ones_used_here():
    Qd, Rd = discrete_weights(Q, R, DT)
    np.testing.assert_allclose(Qd, Q * DT, rtol=0, atol=0)
    np.testing.assert_allclose(Rd, R / DT, rtol=0, atol=0)


@pytest.mark.parametrize("alpha, beta, kappa", SIGMA_PARAMS)
def test_ukf_matches_filterpy_step_by_step(case, alpha, beta, kappa):
    plant, y, u = case
    xs, Ss = _ours(plant, y, u, alpha, beta, kappa)
    xr, Sr = _filterpy_ukf(plant, y, u, alpha, beta, kappa)
    assert xs.shape == xr.shape == (K, plant.nx)
    scale_x = 1.0 + np.abs(xr).max()
    scale_S = 1.0 + np.abs(Sr).max()
    np.testing.assert_allclose(xs, xr, rtol=RTOL, atol=RTOL * scale_x)
    np.testing.assert_allclose(Ss, Sr, rtol=RTOL, atol=RTOL * scale_S)
    # the data are informative: the filter has moved far from x̂_0 towards the plant
    assert np.abs(xr[-1] - XHAT0).max() > 0.5


def test_reference_comparison_is_sensitive(case):
    """Small but real changes of the filter move its estimates far beyond RTOL."""
    plant, y, u = case
    alpha, beta, kappa = SIGMA_PARAMS[0]
    xs, _ = _ours(plant, y, u, alpha, beta, kappa)
    gaps = {
        "beta + 1e-2": _rel_gap(xs, _filterpy_ukf(plant, y, u, alpha, beta + 1e-2, kappa)[0]),
        "predict first": _rel_gap(xs, _filterpy_ukf(plant, y, u, alpha, beta, kappa,
                                                    order="predict_first")[0]),
    }
    if plant.nu:
        gaps["input dropped"] = _rel_gap(xs, _filterpy_ukf(plant, y, u, alpha, beta, kappa,
                                                           use_input=False)[0])
    for what, gap in gaps.items():
        assert gap > 1e3 * RTOL, (what, gap)
