"""Stage 2 judged by its estimates: a trained KKL observer on a linear plant against open loop
and the Kalman–Bucy filter (the EKF of a linear plant) on Test M.

The plant is a lightly damped oscillator ``ẋ = Ax``, ``y = x₁`` (ω = 1, ζ = 0.05): its open-loop
estimate forgets the initial error only as ``e^{−0.05 t}``, so an observer must use ``y`` to
beat it.  Stage 1 is replaced by the exact ``P̂⁻¹ = S`` of the filter ARE (scipy), so the test
judges stage 2 alone: ``ℓ_pde`` and ``ℓ_inv`` make the learned maps a KKL observer and ``ℓ_opt``
pulls its gain towards the Kalman gain ``S CᵀR⁻¹``.

Measured (CPU, float64, the seeds below), Test-M RMSE over t ∈ [15, 30] s of 32 trajectories:
open loop 0.690, EKF 0.0528, trained KKL 0.0684 (KKL / EKF 1.29; stage-2 seeds 1 and 2: 1.24,
1.30; KKL / open loop 0.099).  The same training with ``w_opt = 0`` (no ℓ_opt) gave KKL / EKF
3.12, with ``w_pde = 0`` (no ℓ_pde) 6.73 (KKL / open loop 0.52), and an untrained model
(1 iteration) 13.0 (KKL / open loop 1.00, 17 of 32 never within 0.5).  The bounds below,
KKL < 2 × EKF and KKL < 0.25 × open loop, leave the trained observer a margin of about 1.5× and
2.5×; the EKF bound is failed by each of those broken trainings (w_opt = 0 by 1.6×, w_pde = 0
by 3.4×, untrained by 6.5×), the open-loop bound by the last two.
"""

import casadi as ca
import numpy as np
import pytest
import torch
from scipy import linalg

from kkl_casadi.evaluation.baselines import EKF, OpenLoop
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.kkl import train_observer
from kkl_casadi.riccati import ConstantInfoInv
from kkl_casadi.systems import SymbolicSystem

A = np.array([[0.0, 1.0], [-1.0, -0.1]])
C = np.array([[1.0, 0.0]])
Q, R = 1.0, 1.0
#: a few hundred Adam steps of the smoke architecture (nz = 4, NodeREN with 8 neurons)
STAGE2 = {"iters": 400, "val_every": 400, "ckpt_every": 400, "lr": 1e-2, "lm_steps": 0}


@pytest.fixture
def one_thread():
    """Tiny tensors: one intra-op thread is faster than two on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _oscillator() -> SymbolicSystem:
    # init box inside the circle the oscillator keeps to (|x| ≤ 2√2 < 3): no trajectory leaves
    # the training domain
    x = ca.SX.sym("x", 2)
    return SymbolicSystem(x, ca.mtimes(ca.DM(A), x), x[0], domain=([-3.0, -3.0], [3.0, 3.0]),
                          init_box=([-2.0, -2.0], [2.0, 2.0]), name="oscillator")


def test_trained_kkl_beats_open_loop_and_stays_near_the_kalman_filter(one_thread):
    plant = _oscillator()
    S = linalg.solve_continuous_are(A.T, C.T, Q * np.eye(2), R * np.eye(1))
    obs, met = train_observer(plant, ConstantInfoInv(S), Q, R, variant="kkl_opt_latent",
                              preset="smoke", seed=0, progress=False, options=STAGE2)
    res = evaluate_observers(plant, {"kkl": obs, "open_loop": OpenLoop(plant),
                                     "ekf": EKF(plant, Q, R)},
                             test="M", n_traj=32, seed=0, progress=False, n_boot=200)
    assert res.block["protocol"]["left_domain"]["M"] == 0
    m = res.block["M"]
    kkl, ol, ekf = (m[k]["rmse"] for k in ("kkl", "open_loop", "ekf"))
    assert m["kkl"]["diverged"] == 0 and m["kkl"]["converged"] == m["kkl"]["n_traj"] == 32
    assert np.isfinite(kkl)
    assert kkl < 0.25 * ol, (kkl, ol)
    assert kkl < 2.0 * ekf, (kkl, ekf)


def test_polished_kkl_is_the_kalman_filter_of_a_linear_plant(one_thread):
    """With the Levenberg–Marquardt polish after the same Adam steps the losses fall to ~1e-7
    and the learned observer *is* the Kalman–Bucy filter on Test M.

    Measured (the seeds 0, 1, 2 of stage 2, 30 LM steps on 100 points): KKL / EKF 1.000 on
    each (Adam alone: 1.295, 1.243, 1.298), ℓ_pde ≈ 1e-7.  The bound 1.02 fails for every
    Adam-only training above.
    """
    plant = _oscillator()
    S = linalg.solve_continuous_are(A.T, C.T, Q * np.eye(2), R * np.eye(1))
    obs, met = train_observer(plant, ConstantInfoInv(S), Q, R, variant="kkl_opt_latent",
                              preset="smoke", seed=0, progress=False,
                              options=dict(STAGE2, lm_steps=30, lm_points=100))
    assert met["lm_accepted"] >= 20 and met["l_pde"] < 1e-5 and met["l_inv"] < 1e-5
    res = evaluate_observers(plant, {"kkl": obs, "ekf": EKF(plant, Q, R)}, test="M",
                             n_traj=32, seed=0, progress=False, n_boot=200)
    m = res.block["M"]
    assert m["kkl"]["rmse"] < 1.02 * m["ekf"]["rmse"], (m["kkl"]["rmse"], m["ekf"]["rmse"])
