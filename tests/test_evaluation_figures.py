"""Figures (kkl_casadi.figures): PNG files written atomically, readable, bad input refused."""

import math

import numpy as np
import pytest

from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.evaluation.figures import (figures_from_evaluation, pick_far_trajectory,
                                           plot_error_norm, plot_rmse_bars, plot_trajectory,
                                           plot_weight_comparison)
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.baselines import EKF, OpenLoop
from kkl_casadi.systems import van_der_pol

PNG = b"\x89PNG\r\n\x1a\n"


def _is_png(path):
    data = path.read_bytes()
    return data[:8] == PNG and len(data) > 5000


@pytest.fixture(scope="module")
def result():
    vdp = van_der_pol()
    return evaluate_observers(vdp, {"ekf": EKF(vdp), "open_loop": OpenLoop(vdp)}, ("M", "W"),
                              n_traj=4, seed=0, horizon=2.0, t_window=(1.0, 2.0), n_boot=20,
                              progress=False)


def test_figures_from_evaluation(result, tmp_path):
    paths = figures_from_evaluation(result, tmp_path / "figs", system_name="vdp")
    names = sorted(p.name for p in paths)
    assert names == ["error_norm_M.png", "error_norm_W.png", "rmse_bars.png",
                     "trajectory_M.png", "trajectory_W.png"]
    assert all(_is_png(p) for p in paths)
    assert not list((tmp_path / "figs").glob(".*tmp"))  # no temporary leftovers


def test_individual_plots(result, tmp_path):
    run = result.runs["W"]
    p = plot_trajectory(tmp_path / "t.png", run.plant.t, run.plant.x, run.estimates["ekf"],
                        run.plant.y, index=1, title="one")
    assert _is_png(p)
    panel = {"t": run.plant.t, "x": run.plant.x, "xhat": {"ekf": run.estimates["ekf"]},
             "y": run.plant.y}
    p = plot_weight_comparison(tmp_path / "w.png", {"R = 1": panel, "R = 1e-2": panel})
    assert _is_png(p)
    p = plot_error_norm(tmp_path / "e.png", run.plant.t, run.plant.x, run.estimates)
    assert _is_png(p)
    block = {"M": {"a": {"rmse": 0.1, "rmse_ci": [0.09, 0.11]},
                   "b": {"rmse": math.inf, "rmse_ci": [math.inf, math.inf]},
                   "c": {"rmse": None, "rmse_ci": None}}}
    assert _is_png(plot_rmse_bars(tmp_path / "b.png", block))
    assert _is_png(plot_rmse_bars(tmp_path / "b2.png", result.block, log=True))


def test_pick_far_trajectory():
    x0 = np.zeros((3, 2))
    xh0 = np.array([[1.0, 0.0], [5.0, 0.0], [2.0, 0.0]])
    assert pick_far_trajectory(x0, xh0) == 1
    assert pick_far_trajectory(x0, xh0, valid=[True, False, True]) == 2
    assert pick_far_trajectory(x0, xh0, valid=[False, False, False]) == 1


def test_bad_input(result, tmp_path):
    run = result.runs["M"]
    args = (run.plant.t, run.plant.x, run.estimates["ekf"], run.plant.y)
    with pytest.raises(ConfigError):
        plot_trajectory(tmp_path / "t.pdf", *args)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError):
        plot_trajectory(tmp_path / "file" / "t.png", *args)
    with pytest.raises(ConfigError):
        figures_from_evaluation(result, tmp_path / "file")
    with pytest.raises(DataError):
        plot_trajectory(tmp_path / "t.png", run.plant.t[:-1], *args[1:])
    with pytest.raises(DataError):
        plot_trajectory(tmp_path / "t.png", *args, index=99)
    with pytest.raises(DataError):
        plot_error_norm(tmp_path / "e.png", run.plant.t, run.plant.x,
                        {"bad": run.estimates["ekf"][:, :-1]})
    with pytest.raises(DataError):
        plot_rmse_bars(tmp_path / "b.png", {"protocol": {}})
    with pytest.raises(DataError):
        plot_weight_comparison(tmp_path / "w.png", {"R = 1": {"t": run.plant.t}})
    assert not (tmp_path / "t.png").exists()
