"""The figures as a user reads them (issue 43): every series told apart, a smoke run marked,
the trajectory of each one-trajectory figure named, and the domain count in the same words.

The figures are built by ``figures_from_evaluation`` on a small evaluation (4 trajectories of
2 s) whose observers include a comparison-R variant (``ekf_R0.01``), as a run's do; they are
caught before they are written (``save_figure`` is replaced) and read through their
matplotlib artists.
"""

import logging

import numpy as np
import pytest
import torch
from matplotlib.colors import to_rgba
from matplotlib.transforms import Bbox

from kkl_casadi.evaluation import figures as F
from kkl_casadi.evaluation.baselines import EKF, OpenLoop
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.plant import simulate_plant
from kkl_casadi.evaluation.report import write_report
from kkl_casadi.systems import van_der_pol

PIPELINE = ["kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "pgain", "ekf",
            "open_loop"]
#: every series a run's error_norm_*.png can hold, and more: two comparison weights per base,
#: names outside the style table and their own "_R" variants
SERIES = (PIPELINE + [f"{n}_R0.01" for n in PIPELINE] + [f"{n}_R100" for n in PIPELINE]
          + ["kkl_opt_Rother", "mine", "mine_R0.01", "other", "a", "b", "c", "d", "e"])


@pytest.fixture(scope="module")
def result():
    vdp = van_der_pol()
    obs = {"ekf": EKF(vdp), "open_loop": OpenLoop(vdp), "ekf_R0.01": EKF(vdp, R=0.01)}
    return evaluate_observers(vdp, obs, ("M", "W"), n_traj=4, seed=0, horizon=2.0,
                              t_window=(1.0, 2.0), n_boot=20, progress=False)


@pytest.fixture(scope="module")
def drawn(result, tmp_path_factory):
    """{file name: Figure} of figures_from_evaluation with the smoke note and the weight
    comparison, and the returned Figures."""
    figs = {}

    def keep(fig, path):
        figs[path.name] = fig
        return path

    mp = pytest.MonkeyPatch()
    mp.setattr(F, "save_figure", keep)
    try:
        out = F.figures_from_evaluation(
            result, tmp_path_factory.mktemp("figs"), system_name="vdp",
            trajectory_observers=["ekf"], note=F.SMOKE_NOTE,
            weight_comparison={"R = 1": "ekf", "R = 0.01": "ekf_R0.01"})
    finally:
        mp.undo()
    return figs, out


def _look(line):
    """What tells a drawn curve apart: colour, dash pattern, width, marker and its fill."""
    off, seq = line._unscaled_dash_pattern
    return (to_rgba(line.get_color()), off, None if seq is None else tuple(seq),
            round(line.get_linewidth(), 3), line.get_marker(),
            to_rgba(line.get_markerfacecolor()))


def _overlap(a, b):
    inter = Bbox.intersection(a, b)
    return inter is not None and inter.width * inter.height > 0


def _titles(fig):
    return fig._suptitle.get_text() if fig._suptitle is not None else ""


def test_every_series_has_its_own_style_and_says_its_R():
    styles = F.observer_styles(SERIES)
    looks = {(s["color"].upper(), str(s["linestyle"]), s["linewidth"], s["marker"],
              s["markerfacecolor"]) for s in styles.values()}
    assert len(looks) == len(SERIES)
    for base in PIPELINE:
        for r in ("0.01", "100"):
            v = styles[f"{base}_R{r}"]
            # the base's colour and marker, hollow, wider and never the base's dash pattern
            assert v["color"] == styles[base]["color"] and v["marker"] == styles[base]["marker"]
            assert v["markerfacecolor"] == "white" and v["linewidth"] > styles[base]["linewidth"]
            assert str(v["linestyle"]) not in {str(styles[b]["linestyle"]) for b in PIPELINE}
            assert F.display_name(f"{base}_R{r}") == f"{base}, R = {r}"
        assert F.display_name(base) == base
    assert F.display_name("kkl_opt_Rother") == "kkl_opt, other R"
    assert F.display_name("mine_R0.01") == "mine_R0.01"   # not a known observer: its name


def test_error_norm_draws_every_series_apart():
    t = np.linspace(0.0, 1.0, 11)
    x = np.zeros((3, 11, 2))
    est = {n: x + 0.1 * (k + 1) for k, n in enumerate(SERIES)}
    fig = F.make_error_norm_figure(t, x, est)
    lines = [ln for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
    assert len(lines) == len(SERIES)
    assert len({_look(ln) for ln in lines}) == len(SERIES)
    labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
    assert "ekf, R = 0.01" in labels and "ekf, R = 100" in labels and "ekf" in labels
    # the subtitle says what the dotted curves are
    sub = fig.axes[0].get_title()
    assert "R = 0.01" in sub and "R = 100" in sub and "dotted" in sub


def test_every_figure_of_a_smoke_run_says_so(drawn, result):
    figs, _ = drawn
    assert sorted(figs) == ["error_norm_M.png", "error_norm_W.png", "rmse_bars.png",
                            "trajectory_M.png", "trajectory_W.png",
                            "weights_R_comparison_W.png"]
    assert "untrained" in F.SMOKE_NOTE and "plumbing check" in F.SMOKE_NOTE
    for name, fig in figs.items():
        notes = [tx for tx in fig.texts if tx.get_text() == F.SMOKE_NOTE]
        assert len(notes) == 1 and notes[0].get_visible(), name
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        box = notes[0].get_bbox_patch().get_window_extent(r)
        fb = fig.bbox
        assert fb.x0 <= box.x0 and box.x1 <= fb.x1 and fb.y0 <= box.y0 and box.y1 <= fb.y1, name
        # above the title's text, clear of every axes with its labels and of the legend
        assert fig._suptitle.get_text().startswith("\n"), name
        for ax in fig.axes:
            assert not _overlap(box, ax.get_tightbbox(r)), name
        for leg in fig.legends:
            assert not _overlap(box, leg.get_window_extent(r)), name
    # and a figure not made for a smoke run has no note
    run = result.runs["M"]
    fig = F.make_trajectory_figure(run.plant.t, run.plant.x, run.estimates["ekf"], run.plant.y)
    assert not fig.texts


def test_each_one_trajectory_figure_names_its_trajectory(drawn, result):
    figs, out = drawn
    for test in ("M", "W"):
        run = result.runs[test]
        i = F.pick_far_trajectory(run.plant.x[:, 0], run.xhat0, ~run.plant.left_domain)
        assert f"trajectory {i} (of 0–3)" in _titles(figs[f"trajectory_{test}.png"])
        assert out.trajectories[f"trajectory_{test}.png"] == {"test": test, "index": i,
                                                              "n_traj": 4}
    # the weight comparison draws the trajectory of trajectory_W.png, and says so
    i = out.trajectories["trajectory_W.png"]["index"]
    assert out.trajectories["weights_R_comparison_W.png"]["index"] == i
    fig = figs["weights_R_comparison_W.png"]
    assert f"trajectory {i} (of 0–3), the same as in trajectory_W.png" in _titles(fig)
    x_w = result.runs["W"].plant.x[i, :, 0].numpy()
    for f in (fig, figs["trajectory_W.png"]):
        true = [ln for ln in f.axes[0].get_lines() if ln.get_label() == "true state"]
        np.testing.assert_array_equal(true[0].get_ydata(), x_w)
    assert [ax.get_title() for ax in fig.axes if ax.get_title()] == ["R = 1", "R = 0.01"]
    labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
    assert "ekf" in labels and "ekf, R = 0.01" in labels


def _metrics(figure_trajectories=None):
    protocol = {"dt": 0.01, "horizon": 2.0, "n_traj": 6, "seed": 0, "t_window": [1.0, 2.0],
                "conv_threshold": 0.5, "div_bound": 100.0,
                "bootstrap": {"n_boot": 20, "level": 0.95},
                "tests": {"W": {"name": "W", "sigma_v": 0.0, "sigma_w": 0.25}},
                "left_domain": {"W": 3}}
    m = {"system": "vdp", "preset": "smoke", "seed": 0, "Q": [[1.0]], "R": [[1.0]],
         "stage1": {}, "stage2": {}, "evaluation": {"protocol": protocol,
                                                    "W": {"ekf": {"rmse": 0.1}}},
         "figures": ["trajectory_W.png", "weights_R_comparison_W.png"]}
    if figure_trajectories is not None:
        m["figure_trajectories"] = figure_trajectories
    return m


def _file_line(report, name):
    return next(ln for ln in report.splitlines() if ln.startswith(f"- `{name}`"))


def test_report_names_the_trajectory_of_each_figure():
    t = {"test": "W", "index": 2, "n_traj": 6}
    report = write_report(_metrics({"trajectory_W.png": t, "weights_R_comparison_W.png": t}))
    traj = _file_line(report, "trajectory_W.png")
    weights = _file_line(report, "weights_R_comparison_W.png")
    assert "Test W trajectory 2 (of 0–5)" in traj and "farthest initial guess" in traj
    assert "Test W trajectory 2 (of 0–5)" in weights
    assert "the same trajectory as `trajectory_W.png`" in weights
    # another index: not called the same; a run that did not record them: the title has it
    other = dict(t, index=4)
    report = write_report(_metrics({"trajectory_W.png": t,
                                    "weights_R_comparison_W.png": other}))
    assert "the same trajectory" not in _file_line(report, "weights_R_comparison_W.png")
    for name in ("trajectory_W.png", "weights_R_comparison_W.png"):
        assert "its index is in the figure's title" in _file_line(write_report(_metrics()),
                                                                    name)


REPORT_WORDS = "Plant trajectories that left the domain (still scored): Test W: 3 of 6"


def test_report_counts_left_domain_per_test_of_the_evaluation():
    assert REPORT_WORDS in write_report(_metrics())


def test_simulator_warning_uses_the_report_words(caplog):
    """The simulator's warning and report.md say the same sentence about the same count."""
    vdp = van_der_pol()
    x0 = torch.tensor([[0.5, 0.5], [3.9, 3.9], [-3.9, 3.9]], dtype=torch.float64)
    with caplog.at_level(logging.WARNING, logger="kkl_casadi.evaluation.plant"):
        plant = simulate_plant(vdp, x0, "W", horizon=1.0, seed=0)
    n = int(plant.left_domain.sum())
    assert n >= 1
    assert (f"vdp: Plant trajectories that left the domain (still scored): Test W: {n} of 3"
            .lower() in caplog.text.lower())
