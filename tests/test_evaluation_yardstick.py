"""The yardstick (kkl_casadi.evaluation.yardstick) and the protocol version checks."""

import math

import numpy as np
import pytest
import torch

from kkl_casadi.errors import ConfigError
from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.protocol import (PROTOCOL_VERSION, check_protocol_versions,
                                            protocol_version)
from kkl_casadi.evaluation.yardstick import compare_with_yardstick, ratio_over, yardstick_name
from kkl_casadi.observer import Observer
from kkl_casadi.systems import van_der_pol


def test_yardstick_is_the_lowest_finite_rmse_of_the_filters():
    block = {"ekf": {"rmse": 0.2}, "ukf": {"rmse": 0.1}, "ekf_ct": {"rmse": math.inf},
             "kkl_opt": {"rmse": 0.01}, "pgain": {"rmse": 0.001}}
    assert yardstick_name(block) == "ukf"            # learned observers and pgain never count
    block["ukf"]["rmse"] = None                       # inf read back from JSON
    assert yardstick_name(block) == "ekf"
    assert yardstick_name({"ekf": {"rmse": 0.3}, "ekf_ct": {"rmse": 0.3}}) == "ekf"   # tie
    assert yardstick_name({"ekf": {"rmse": math.inf}, "ukf": {"rmse": math.inf}}) == "ekf"
    assert yardstick_name({"kkl_opt": {"rmse": 0.1}}) is None
    assert ratio_over(0.2, 0.1) == pytest.approx(2.0)
    assert ratio_over(0.2, math.inf) is None and ratio_over(math.inf, 0.1) is None
    assert ratio_over(0.2, 0.0) is None and ratio_over(None, 0.1) is None


class _Offset(Observer):
    """The true state plus a constant offset; trajectory 0 sent to 1e3 (diverged)."""

    name = "offset"

    def __init__(self, x, offset):
        self.x, self.offset = x, offset

    def simulate(self, y, xhat0, dt):
        out = self.x + self.offset
        out[0, -1] = 1e3
        return out


def test_compare_with_yardstick_by_hand():
    vdp = van_der_pol()
    kw = dict(n_traj=6, horizon=4.0, t_window=(2.0, 4.0), progress=False, n_boot=10, seed=3)
    filters = {"ekf": EKF(vdp), "ukf": UKF(vdp), "ekf_ct": EKFContinuous(vdp)}
    first = evaluate_observers(vdp, filters, test="M", **kw)
    x = first.runs["M"].plant.x
    ev = evaluate_observers(vdp, {**filters, "kkl_opt": _Offset(x, 0.05)}, test="M", **kw)
    cmp = compare_with_yardstick(ev)["M"]
    block = ev.block["M"]
    ys = min(("ekf", "ukf", "ekf_ct"), key=lambda f: block[f]["rmse"])
    assert cmp["observer"] == ys and cmp["rmse"] == block[ys]["rmse"]
    r = cmp["ratios"]["kkl_opt"]
    assert r["diverged"] == 1 and r["diverged_ok"] is (cmp["diverged"] >= 1)
    t = ev.runs["M"].plant.t.numpy()
    w = (t >= 2.0 - 1e-9) & (t <= 4.0 + 1e-9)
    xn = x.numpy()
    e_ys = np.sum((ev.runs["M"].estimates[ys].numpy()[:, w] - xn[:, w]) ** 2, -1)
    e_own = np.sum((ev.runs["M"].estimates["kkl_opt"].numpy()[:, w] - xn[:, w]) ** 2, -1)
    # over all trajectories, the diverged one included (its last sample is 1e3)
    assert r["ratio"] == pytest.approx(math.sqrt(e_own.mean() / e_ys.mean()), rel=1e-10)
    assert r["ratio"] > 10
    # over the 5 where neither diverged: 0.05·√2 (the offset on both states) over the
    # yardstick's RMSE on the same trajectories
    assert r["n_both"] == 5
    ref = math.sqrt(2 * 0.05 ** 2) / math.sqrt(e_ys[1:].mean())
    assert r["ratio_both"] == pytest.approx(ref, rel=1e-10)


def test_protocol_versions_are_not_mixed():
    new = {"protocol_version": PROTOCOL_VERSION, "evaluation": {"protocol": {"version": 2}}}
    old = {"evaluation": {"protocol": {"dt": 0.01}}}          # 0.1 wrote no version
    assert protocol_version(new) == 2 and protocol_version(old) == 1
    assert protocol_version({"evaluation": {"protocol": {"version": 2}}}) == 2
    assert check_protocol_versions({"a": new, "b": dict(new)}) == 2
    with pytest.raises(ConfigError, match="different protocol versions.*version 1: b"):
        check_protocol_versions({"a": new, "b": old})


def test_sweep_summary_refuses_runs_of_two_protocol_versions():
    from kkl_casadi.job.sweep import summarize

    def metrics(seed, version):
        block = {"kkl_opt": {"rmse": 0.1, "diverged": 0}, "ekf": {"rmse": 0.1, "diverged": 0}}
        m = {"system": "vdp", "preset": "quick", "seed": seed, "R": [[1.0]],
             "evaluation": {"protocol": {"n_traj": 100}, "M": block, "W": block}}
        if version == 2:
            m["protocol_version"] = 2
        return m

    assert summarize({0: metrics(0, 2), 1: metrics(1, 2)})["protocol_version"] == 2
    with pytest.raises(ConfigError, match="not comparable"):
        summarize({0: metrics(0, 2), 1: metrics(1, 1)})


def test_old_alignment_observer_is_scored_with_a_warning():
    """A user's observer of the 0.1 alignment (N + 1 estimates for N samples) still runs: its
    first N estimates are scored and a DeprecationWarning says what to change."""
    vdp = van_der_pol()

    class OldStyle(Observer):
        name = "old"

        def simulate(self, y, xhat0, dt):
            return xhat0[:, None].expand(-1, y.shape[1] + 1, -1).clone()

    kw = dict(n_traj=2, horizon=0.5, t_window=(0.0, 0.5), progress=False, n_boot=10)
    with pytest.warns(DeprecationWarning, match="one estimate more than there are samples"):
        ev = evaluate_observers(vdp, {"old": OldStyle()}, "M", **kw)
    xh = ev.runs["M"].estimates["old"]
    assert xh.shape == ev.runs["M"].plant.x.shape
    assert torch.equal(xh[:, 0], ev.runs["M"].xhat0)
