"""Figures (kkl_casadi.evaluation.figures): what is drawn, how it is laid out, what is written.

The checks build each figure with its ``make_*`` function, draw it on the Agg canvas and look at
the artists: the data of each line against an independent NumPy computation, colours and dashes
against the style table, legends and labels against the window extents of the axes and of the
figure, and the written PNG's pixel size against figsize × dpi.
"""

import math

import numpy as np
import pytest
from matplotlib.colors import to_rgba
from matplotlib.image import imread
from matplotlib.transforms import Bbox

from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.evaluation import figures as F
from kkl_casadi.evaluation.baselines import EKF, OpenLoop
from kkl_casadi.evaluation.figures import (figures_from_evaluation, pick_far_trajectory,
                                           plot_error_norm, plot_rmse_bars, plot_trajectory,
                                           plot_weight_comparison)
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.systems import van_der_pol

# the published Okabe–Ito colours (Okabe & Ito 2008, "Color universal design")
OKABE_ITO_HEX = {"#000000", "#E69F00", "#56B4E9", "#009E73", "#F0E442", "#0072B2", "#D55E00",
                 "#CC79A7"}
PIPELINE_NAMES = ["kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "pgain", "ekf",
                  "open_loop"]


@pytest.fixture(scope="module")
def result():
    vdp = van_der_pol()
    return evaluate_observers(vdp, {"ekf": EKF(vdp), "open_loop": OpenLoop(vdp)}, ("M", "W"),
                              n_traj=4, seed=0, horizon=2.0, t_window=(1.0, 2.0), n_boot=20,
                              progress=False)


def _synthetic(ny=1, n_traj=3, names=("kkl_opt", "ekf")):
    """A batch of known trajectories: x = (sin, cos) with offsets, estimates shifted by
    known amounts, y = the first ``ny`` states plus a ripple."""
    t = np.linspace(0.0, 4.0, 401)
    base = np.stack([np.sin(t), np.cos(t)], axis=-1)
    x = np.stack([base + 0.1 * b for b in range(n_traj)])
    est = {n: x + (0.2 + 0.3 * k) * np.exp(-t)[None, :, None] * np.array([1.0, -0.5])
           for k, n in enumerate(names)}
    y = x[:, :-1, :ny] + 0.05 * np.sin(40 * t[:-1])[None, :, None]
    return t, x, est, y


def _drawn(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _area(a, b):
    inter = Bbox.intersection(a, b)
    return 0.0 if inter is None else inter.width * inter.height


def _assert_legends_off_data(fig):
    """Every legend lies inside the figure and clear of every axes with its tick labels, axis
    labels and title, and of the figure title."""
    renderer = _drawn(fig)
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    assert legends, "the figure has no legend"
    for leg in legends:
        lb = leg.get_window_extent(renderer)
        for ax in fig.axes:
            assert _area(lb, ax.get_window_extent(renderer)) == 0.0, \
                f"legend {lb} overlaps the data area {ax.get_window_extent(renderer)}"
            assert _area(lb, ax.get_tightbbox(renderer, for_layout_only=False)) == 0.0, \
                f"legend {lb} overlaps the labels of the axes {ax.get_tightbbox(renderer)}"
        if fig._suptitle is not None:
            assert _area(lb, fig._suptitle.get_window_extent(renderer)) == 0.0, \
                "legend overlaps the title"
        _assert_inside(fig, lb, "legend")


def _assert_inside(fig, bb, what):
    fb = fig.bbox
    assert fb.x0 - 0.5 <= bb.x0 and bb.x1 <= fb.x1 + 0.5, f"{what} {bb} leaves the figure {fb}"
    assert fb.y0 - 0.5 <= bb.y0 and bb.y1 <= fb.y1 + 0.5, f"{what} {bb} leaves the figure {fb}"


def _assert_text_inside(fig):
    renderer = _drawn(fig)
    texts = list(fig.texts)
    if fig._suptitle is not None:
        texts.append(fig._suptitle)
    for ax in fig.axes:
        texts += [ax.title, ax.xaxis.label, ax.yaxis.label] + list(ax.texts)
        # the drawn tick labels, axis labels and title together
        _assert_inside(fig, ax.get_tightbbox(renderer, for_layout_only=False), "axes labels")
    for txt in texts:
        if txt.get_text() and txt.get_visible():
            _assert_inside(fig, txt.get_window_extent(renderer), repr(txt.get_text()))


def _lines_by_label(ax):
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def _dash(line):
    """The dash pattern of a drawn line, ``(offset, on-off sequence or None)``."""
    off, seq = line._unscaled_dash_pattern
    return off, None if seq is None else tuple(seq)


def _dash_of(style):
    return (0, None) if style == "-" else (style[0], tuple(style[1]))


def _same_color(a, b):
    return np.allclose(to_rgba(a), to_rgba(b))


def test_style_table_is_distinct_and_colour_blind_safe():
    styles = F.observer_styles(PIPELINE_NAMES + ["kkl_opt_R0.01", "ekf_R0.01", "mine", "other"])
    keys = {(s["color"].upper(), str(s["linestyle"]), s["marker"], s["markerfacecolor"])
            for s in styles.values()}
    assert len(keys) == len(styles)  # no two observers look alike
    base_colors = [styles[n]["color"].upper() for n in PIPELINE_NAMES]
    assert len(set(base_colors)) == len(PIPELINE_NAMES)
    assert len({str(styles[n]["linestyle"]) for n in PIPELINE_NAMES}) == len(PIPELINE_NAMES)
    assert len({styles[n]["marker"] for n in PIPELINE_NAMES}) == len(PIPELINE_NAMES)
    okabe = [c for c in base_colors if c in OKABE_ITO_HEX]
    assert len(okabe) >= 6 and "#F0E442" not in base_colors  # no yellow lines on white
    # a comparison-R variant: its base's colour and marker, another dash, hollow marker
    assert styles["kkl_opt_R0.01"]["color"] == styles["kkl_opt"]["color"]
    assert styles["kkl_opt_R0.01"]["marker"] == styles["kkl_opt"]["marker"]
    assert styles["kkl_opt_R0.01"]["linestyle"] != styles["kkl_opt"]["linestyle"]
    assert styles["kkl_opt_R0.01"]["markerfacecolor"] == "white"
    # unknown names: the fallback cycle, not a pipeline colour
    assert styles["mine"]["color"] != styles["other"]["color"]
    assert styles["mine"]["color"] not in base_colors
    # the style of a name does not depend on the other names drawn with it
    assert F.observer_styles(["ekf"])["ekf"] == styles["ekf"]


def test_trajectory_lines_data_and_styles():
    t, x, est, y = _synthetic(ny=1)
    fig = F.make_trajectory_figure(t, x, est, y, index=2, title="one")
    axes = fig.axes
    assert len(axes) == 3
    table = F.observer_styles(list(est))
    for i in range(2):
        lines = _lines_by_label(axes[i])
        np.testing.assert_array_equal(lines["true state"].get_ydata(), x[2, :, i])
        for name in est:
            ln = lines[name]
            np.testing.assert_array_equal(ln.get_ydata(), est[name][2, :, i])
            assert _same_color(ln.get_color(), F.OBSERVER_STYLES[name]["color"])
            assert ln.get_marker() == F.OBSERVER_STYLES[name]["marker"]
            assert _dash(ln) == _dash_of(table[name]["linestyle"])
        assert _same_color(lines["true state"].get_color(), "black")
    (meas,) = _lines_by_label(axes[2]).values()
    np.testing.assert_array_equal(meas.get_xdata(), t[:-1])
    np.testing.assert_array_equal(meas.get_ydata(), y[2, :, 0])
    _assert_legends_off_data(fig)
    _assert_text_inside(fig)


def test_two_outputs_get_two_styles():
    t, x, est, y = _synthetic(ny=2)
    fig = F.make_trajectory_figure(t, x, est, y)
    assert len(fig.axes) == 4       # two states, then one row per output (noisy: apart)
    (a,) = _lines_by_label(fig.axes[2]).values()
    (b,) = _lines_by_label(fig.axes[3]).values()
    assert (a.get_label(), b.get_label()) == ("measured $y_1$", "measured $y_2$")
    assert [ax.get_ylabel() for ax in fig.axes[2:]] == ["output $y_1$", "output $y_2$"]
    assert not _same_color(a.get_color(), b.get_color())
    # the legend lists both outputs with their own style
    leg = fig.legends[0]
    labels = [tx.get_text() for tx in leg.get_texts()]
    assert "measured $y_1$" in labels and "measured $y_2$" in labels
    _assert_legends_off_data(fig)


def test_known_inputs_get_their_own_row():
    t, x, est, y = _synthetic(ny=1)
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, (*y.shape[:2], 2))
    fig = F.make_trajectory_figure(t, x, est, y, index=1, u=u)
    assert len(fig.axes) == 4                    # two states, the output, the input
    lines = _lines_by_label(fig.axes[3])
    assert sorted(lines) == ["known input $u_1$", "known input $u_2$"]
    for i, name in enumerate(sorted(lines)):
        np.testing.assert_array_equal(lines[name].get_ydata(), u[1, :, i])
        assert _same_color(lines[name].get_color(), F.INPUT_STYLES[i]["color"])
    _assert_legends_off_data(fig)
    _assert_text_inside(fig)
    with pytest.raises(DataError, match="u has"):
        F.make_trajectory_figure(t, x, est, y, u=u[:, :5])


def test_weight_comparison_layout():
    t, x, est, y = _synthetic()
    panel = {"t": t, "x": x, "xhat": {"kkl_opt": est["kkl_opt"]}, "y": y}
    fig = F.make_weight_comparison_figure({"R = 1": panel, "R = 0.01": panel}, index=1)
    w, h = fig.get_size_inches()
    assert w == pytest.approx(F.WIDTH)
    grid = fig.axes[0].get_subplotspec().get_gridspec()
    assert (grid.nrows, grid.ncols) == (3, 2)
    left = [ax for ax in fig.axes if ax.get_subplotspec().colspan.start == 0]
    right = [ax for ax in fig.axes if ax.get_subplotspec().colspan.start == 1]
    assert all(ax.get_ylabel() for ax in left) and not any(ax.get_ylabel() for ax in right)
    assert [ax.get_title() for ax in fig.axes if ax.get_title()] == ["R = 1", "R = 0.01"]
    assert len(fig.legends) == 1
    labels = [tx.get_text() for tx in fig.legends[0].get_texts()]
    assert len(labels) == len(set(labels)) == 3  # truth, kkl_opt, measured y: once each
    _assert_legends_off_data(fig)
    _assert_text_inside(fig)


def test_error_norm_median_and_styles():
    t, x, est, _ = _synthetic(names=PIPELINE_NAMES + ["kkl_opt_R0.01", "pgain_R0.01",
                                                     "ekf_R0.01"])
    fig = F.make_error_norm_figure(t, x, est)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    by_label = _lines_by_label(ax)
    assert list(by_label) == [F.display_name(n) for n in est]   # "kkl_opt, R = 0.01"
    lines = {n: by_label[F.display_name(n)] for n in est}
    table = F.observer_styles(list(est))
    for name, xh in est.items():
        ref = np.median(np.linalg.norm(xh - x, axis=-1), axis=0)
        np.testing.assert_allclose(lines[name].get_ydata(), ref, rtol=1e-12)
        assert _same_color(lines[name].get_color(), table[name]["color"])
        assert lines[name].get_marker() == table[name]["marker"]
        assert _dash(lines[name]) == _dash_of(table[name]["linestyle"])
    # one quartile band per observer, in its colour, spanning the quartiles of the error;
    # none for a comparison-R variant drawn with its base (two bands of one colour)
    banded = {n: xh for n, xh in est.items() if "_R" not in n}
    assert len(ax.collections) == len(banded) == len(PIPELINE_NAMES)
    for band, (name, xh) in zip(ax.collections, banded.items()):
        e = np.linalg.norm(xh - x, axis=-1)
        assert _same_color(band.get_facecolor()[0][:3], table[name]["color"])
        ys = band.get_paths()[0].vertices[:, 1]
        assert ys.min() == pytest.approx(np.quantile(e, 0.25, axis=0).min(), rel=1e-12)
        assert ys.max() == pytest.approx(np.quantile(e, 0.75, axis=0).max(), rel=1e-12)
    # each pipeline observer keeps the colour of the table
    for name in PIPELINE_NAMES:
        assert _same_color(lines[name].get_color(), F.OBSERVER_STYLES[name]["color"])
    _assert_legends_off_data(fig)
    _assert_text_inside(fig)


def _block(n_obs, *, spread=1.0, diverged=0):
    names = [f"observer_{i}" for i in range(n_obs)]
    out = {}
    for k, test in enumerate(("M", "W")):
        out[test] = {}
        for i, n in enumerate(names):
            r = 0.05 * spread ** (i / max(n_obs - 1, 1)) * (1 + 0.1 * k)
            out[test][n] = {"rmse": r, "rmse_ci": [0.9 * r, 1.1 * r],
                            "diverged": diverged if i == 0 else 0, "n_traj": 20}
    out["protocol"] = {"n_traj": 20}
    return out


@pytest.mark.parametrize("n_obs", [1, 3, 10])
def test_rmse_chart_readable(n_obs):
    block = _block(n_obs, spread=100.0, diverged=2)
    fig = F.make_rmse_figure(block)
    w, h = fig.get_size_inches()
    assert w == pytest.approx(F.WIDTH) and w / h < 3.0
    ax = fig.axes[0]
    assert ax.get_xscale() == ("log" if n_obs > 1 else "linear")
    renderer = _drawn(fig)
    ticks = [lab for lab in ax.get_yticklabels() if lab.get_text()]
    assert [lab.get_text() for lab in ticks] == [f"observer_{i}" for i in range(n_obs)]
    assert all(lab.get_fontsize() >= 8 for lab in ticks)
    boxes = [lab.get_window_extent(renderer) for lab in ticks]
    for i in range(len(boxes) - 1):  # tick labels do not overlap one another
        assert _area(boxes[i], boxes[i + 1]) == 0.0
    # one bar per (observer, test) ending at its RMSE, the first observer at the top
    bars = [p for p in ax.patches if p.get_width() > 0]
    assert len(bars) == 2 * n_obs
    ends = sorted(round(b.get_x() + b.get_width(), 12) for b in bars)
    want = sorted(round(block[k][n]["rmse"], 12) for k in ("M", "W") for n in block[k]
                  if n.startswith("observer_"))
    np.testing.assert_allclose(ends, want, rtol=1e-9)
    top_bar = min(bars, key=lambda b: b.get_y())
    assert top_bar.get_x() + top_bar.get_width() == pytest.approx(block["M"]["observer_0"]
                                                                   ["rmse"])
    texts = [tx.get_text() for tx in ax.texts]
    for k in ("M", "W"):
        for n in block[k]:
            if n.startswith("observer_"):
                r = block[k][n]["rmse"]
                assert any(tx.startswith(f"{r:.3g}") for tx in texts), (r, texts)
    assert sum("2/20 diverged" in tx for tx in texts) == 2
    ab = ax.get_window_extent(renderer)
    for tx in ax.texts:  # value labels inside the axes, clear of the frame
        bb = tx.get_window_extent(renderer)
        assert ab.x0 <= bb.x0 and bb.x1 <= ab.x1 and ab.y0 <= bb.y0 and bb.y1 <= ab.y1
    _assert_legends_off_data(fig)
    _assert_text_inside(fig)


def test_rmse_chart_scale_and_nonfinite():
    assert F.make_rmse_figure(_block(4, spread=2.0)).axes[0].get_xscale() == "linear"
    assert F.make_rmse_figure(_block(4, spread=2.0), log=True).axes[0].get_xscale() == "log"
    block = {"M": {"a": {"rmse": 0.1, "rmse_ci": [0.09, 0.11], "diverged": 0, "n_traj": 5},
                   "b": {"rmse": math.inf, "rmse_ci": [math.inf, math.inf], "diverged": 5,
                         "n_traj": 5},
                   "c": {"rmse": None, "rmse_ci": None}}}
    fig = F.make_rmse_figure(block)
    ax = fig.axes[0]
    texts = [tx.get_text() for tx in ax.texts]
    assert texts[0] == "0.1" and texts[1].startswith("∞") and "5/5 diverged" in texts[1]
    assert texts[2] == "n/a"
    hatched = [p for p in ax.patches if p.get_hatch()]
    assert len(hatched) == 2  # the infinite and the missing RMSE
    _assert_text_inside(fig)


def test_figures_from_evaluation(result, tmp_path):
    paths = figures_from_evaluation(result, tmp_path / "figs", system_name="vdp")
    names = sorted(p.name for p in paths)
    assert names == ["error_norm_M.png", "error_norm_W.png", "rmse_bars.png",
                     "trajectory_M.png", "trajectory_W.png"]
    assert not list((tmp_path / "figs").glob(".*tmp"))  # no temporary leftovers
    for p in paths:
        img = imread(p)
        assert img.shape[1] == round(F.WIDTH * F.DPI), p.name  # one width for all
        assert 0.2 < img.shape[0] / img.shape[1] < 1.2, p.name
        assert np.ptp(img[..., :3]) > 0.5  # something is drawn
    # the trajectory figure shows the trajectory pick_far_trajectory chooses
    run = result.runs["M"]
    i = pick_far_trajectory(run.plant.x[:, 0], run.xhat0, ~run.plant.left_domain)
    fig = F.make_trajectory_figure(run.plant.t, run.plant.x, {"ekf": run.estimates["ekf"]},
                                   run.plant.y, index=i)
    np.testing.assert_allclose(_lines_by_label(fig.axes[0])["true state"].get_ydata(),
                               run.plant.x[i, :, 0].numpy())


def test_png_size_is_figsize_times_dpi(result, tmp_path):
    run = result.runs["W"]
    p = plot_trajectory(tmp_path / "t.png", run.plant.t, run.plant.x, run.estimates["ekf"],
                        run.plant.y, index=1, title="one")
    fig = F.make_trajectory_figure(run.plant.t, run.plant.x, run.estimates["ekf"],
                                   run.plant.y, index=1, title="one")
    w, h = fig.get_size_inches()
    assert imread(p).shape[:2] == (round(h * F.DPI), round(w * F.DPI))
    panel = {"t": run.plant.t, "x": run.plant.x, "xhat": {"ekf": run.estimates["ekf"]},
             "y": run.plant.y}
    p = plot_weight_comparison(tmp_path / "w.png", {"R = 1": panel, "R = 1e-2": panel,
                                                    "R = 1e-4": panel})
    assert imread(p).shape[1] == round(1.5 * F.WIDTH * F.DPI)  # half the width per panel
    p = plot_error_norm(tmp_path / "e.png", run.plant.t, run.plant.x, run.estimates)
    w, h = F.make_error_norm_figure(run.plant.t, run.plant.x, run.estimates).get_size_inches()
    assert imread(p).shape[:2] == (round(h * F.DPI), round(w * F.DPI))
    p = plot_rmse_bars(tmp_path / "b.png", result.block, log=True)
    w, h = F.make_rmse_figure(result.block).get_size_inches()
    assert imread(p).shape[:2] == (round(h * F.DPI), round(w * F.DPI))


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
