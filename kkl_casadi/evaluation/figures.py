"""The paper's figures and the Monte-Carlo summary plots, as PNG files.

Matplotlib is used through its object API with the Agg canvas only (no pyplot state, no
display needed). Each plot has a pure builder returning a :class:`matplotlib.figure.Figure`
(``make_*``) and a writer (``plot_*``) that renders it to memory and writes it atomically with
:func:`kkl_casadi.storage.atomic_write_bytes`.

* :func:`plot_trajectory` — Figs 1–2 of the paper: true states, estimates and the noisy
  measurement of one trajectory (Test M, observer started far from the truth).
* :func:`plot_weight_comparison` — Figs 3–4: the same trajectory under Test W for observers
  trained with different R (e.g. R = 1 left, R = 10⁻² right), side by side.
* :func:`plot_rmse_bars` — RMSE of every observer per test as horizontal bars, bootstrap
  interval as error bars, value and diverged count written next to each bar.
* :func:`plot_error_norm` — ``|x̂ − x|`` against time (log scale): median and inter-quartile
  band over the Monte-Carlo set.
* :func:`figures_from_evaluation` — all of the above that one evaluation allows (with the
  weight comparison drawn on the same Test W trajectory as ``trajectory_W.png``).

Every figure is :data:`WIDTH` inches wide (a two-column paper's text width; more only for a
weight comparison with more than two panels) and written at :data:`DPI`, so the PNG is
``figsize × DPI`` pixels. Legends sit outside the axes, in a row below them (clear of the
title above and of the axis labels). Each observer is
drawn with the colour, dash pattern and marker of :data:`OBSERVER_STYLES` (see
:func:`observer_styles`), so an observer looks the same in every figure; the measured outputs
take :data:`OUTPUT_STYLES` in turn, one row each. Every builder takes ``note``: a line drawn
in a red box above the title (a smoke run's figures carry :data:`SMOKE_NOTE`).
"""

from __future__ import annotations

import io
import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, DataError
from ..storage import atomic_write_bytes
from .metrics import as_numpy

log = logging.getLogger(__name__)

__all__ = ["DPI", "INPUT_STYLES", "OBSERVER_STYLES", "OKABE_ITO", "OUTPUT_STYLES",
           "SMOKE_NOTE", "TRUE_STYLE", "WIDTH", "Figures", "display_name",
           "figures_from_evaluation", "make_error_norm_figure", "make_rmse_figure",
           "make_trajectory_figure", "make_weight_comparison_figure", "observer_styles",
           "pick_far_trajectory", "plot_error_norm", "plot_rmse_bars", "plot_trajectory",
           "plot_weight_comparison", "save_figure"]

#: Resolution of every PNG (dots per inch).
DPI = 150
#: Width of every figure in inches.
WIDTH = 7.0
#: Height of one state / output row of a trajectory figure, in inches.
_ROW_HEIGHT = 1.55

#: The colour-blind-safe palette of Okabe & Ito (2008), "Color universal design".
OKABE_ITO = {"black": "#000000", "orange": "#E69F00", "sky_blue": "#56B4E9",
             "green": "#009E73", "yellow": "#F0E442", "blue": "#0072B2",
             "vermillion": "#D55E00", "purple": "#CC79A7"}

_DOTTED = (0, (1, 1.5))
#: Dash patterns of the comparison-R variants of one base observer, in turn: dotted first, then
#: patterns that no entry of :data:`OBSERVER_STYLES` uses.
_VARIANT_DASHES = (_DOTTED, (0, (1, 1.5, 1, 1.5, 5, 1.5)), (0, (1, 3.5)))
#: Line width of an observer's curve; a comparison-R variant's dotted line is drawn wider so
#: that its dots stay visible next to the base observer's line.
_LW, _LW_VARIANT = 1.25, 1.75

#: The note every figure of a smoke-preset run carries (see ``note`` of the builders).
SMOKE_NOTE = ("smoke preset: untrained models, a plumbing check; "
              "these curves and numbers mean nothing")

#: Style of each observer the pipeline runs: ``color``, ``linestyle``, ``marker``. The learned
#: KKL variants and the baselines each have their own colour (Okabe–Ito; open loop in grey), dash
#: pattern and marker, so they stay apart in greyscale too. A name ``<base>_R<weight>`` whose
#: ``<base>`` is in the table (the same observer run with the comparison weight R, see
#: :func:`kkl_casadi.job.pipeline.compare_name`) is drawn in the colour of ``<base>``, dotted
#: and wider, with a hollow marker, and labelled ``<base>, R = <weight>`` (:func:`display_name`).
#: Other names take :data:`_FALLBACK_STYLES` in order of appearance.
OBSERVER_STYLES: dict[str, dict[str, Any]] = {
    "kkl_opt": {"color": OKABE_ITO["blue"], "linestyle": "-", "marker": "o"},
    "kkl_opt_latent": {"color": OKABE_ITO["sky_blue"], "linestyle": (0, (6, 2)),
                       "marker": "s"},
    "kkl_contract": {"color": OKABE_ITO["vermillion"], "linestyle": (0, (6, 2, 1.5, 2)),
                     "marker": "^"},
    "kkl_heuristic": {"color": OKABE_ITO["purple"],
                      "linestyle": (0, (6, 2, 1.5, 2, 1.5, 2)), "marker": "v"},
    "pgain": {"color": OKABE_ITO["orange"], "linestyle": (0, (10, 3)), "marker": "D"},
    "ekf": {"color": OKABE_ITO["green"], "linestyle": (0, (3, 1.5)), "marker": "P"},
    "open_loop": {"color": "#707070", "linestyle": (0, (12, 3, 3, 3)), "marker": "X"},
}

#: Styles of observer names outside :data:`OBSERVER_STYLES` (Paul Tol's colour-blind-safe
#: "muted" colours not close to an Okabe–Ito one), used in turn and then repeated.
_FALLBACK_STYLES: tuple[dict[str, Any], ...] = (
    {"color": "#882255", "linestyle": (0, (5, 1.5)), "marker": "*"},
    {"color": "#44AA99", "linestyle": (0, (8, 2, 2, 2)), "marker": "h"},
    {"color": "#999933", "linestyle": (0, (2, 1)), "marker": "<"},
    {"color": "#332288", "linestyle": (0, (10, 2, 2, 2, 2, 2)), "marker": ">"},
    {"color": "#CC6677", "linestyle": (0, (4, 2)), "marker": "p"},
)

#: The true state in trajectory figures.
TRUE_STYLE: dict[str, Any] = {"color": OKABE_ITO["black"], "linestyle": "-", "lw": 1.7}

#: The measured outputs ``y₁, y₂, …`` in turn (thin solid lines: the signal is noisy, and
#: each output has a row of its own, so a dash pattern would only break up the signal).
OUTPUT_STYLES: tuple[dict[str, Any], ...] = (
    {"color": "#505050", "linestyle": "-"},
    {"color": "#AA3377", "linestyle": "-"},
    {"color": "#228833", "linestyle": "-"},
    {"color": "#4477AA", "linestyle": "-"},
)

#: The known inputs ``u₁, u₂, …`` of a forced plant in turn (drawn as held steps).
INPUT_STYLES: tuple[dict[str, Any], ...] = (
    {"color": "#997700", "linestyle": "-"},
    {"color": "#882255", "linestyle": (0, (4, 1.5))},
)

#: Bar colours of the tests in the RMSE chart (dark and light, distinct in greyscale).
_TEST_COLORS = ("#3B6FB6", "#E69F00", "#7B5AA6", "#66A61E")

_VARIANT = re.compile(r"^(?P<base>.+)_R(?P<tag>[^_]+)$")


def _variant(name: str) -> tuple[str, str] | None:
    """``(base, weight)`` of a comparison-R name ``<base>_R<weight>`` whose base is a known
    observer, else None."""
    m = _VARIANT.match(name)
    return (m["base"], m["tag"]) if m and m["base"] in OBSERVER_STYLES else None


def display_name(name: str) -> str:
    """The legend label of an observer: its name, or ``<base>, R = <weight>`` for the
    comparison-R variant ``<base>_R<weight>`` of a known observer (``<base>, other R`` when
    the weight is not a multiple of the identity)."""
    v = _variant(name)
    if v is None:
        return name
    return f"{v[0]}, other R" if v[1] == "other" else f"{v[0]}, R = {v[1]}"


def observer_styles(names: Sequence[str]) -> dict[str, dict[str, Any]]:
    """The line style of each observer in ``names``.

    Parameters
    ----------
    names : sequence of str
        Observer names, in the order they are drawn.

    Returns
    -------
    dict
        ``name -> {"color", "linestyle", "marker", "markerfacecolor", "linewidth"}``: the
        entry of :data:`OBSERVER_STYLES`; for ``<base>_R<weight>`` with a known ``<base>``, the
        colour and marker of ``<base>``, a hollow marker, a wider line and the next pattern of
        :data:`_VARIANT_DASHES` among the variants of that base (dotted for the first); for
        any other name the next entry of the fallback cycle. No two names get the same style.
    """
    out, k, per_base = {}, 0, {}
    for name in names:
        if name in out:
            continue
        v = _variant(name)
        if name in OBSERVER_STYLES:
            st = dict(OBSERVER_STYLES[name])
            st["markerfacecolor"] = st["color"]
            st["linewidth"] = _LW
        elif v is not None:
            st = dict(OBSERVER_STYLES[v[0]])
            j = per_base[v[0]] = per_base.get(v[0], -1) + 1
            st["linestyle"] = _VARIANT_DASHES[j % len(_VARIANT_DASHES)]
            st["markerfacecolor"] = "white"
            st["linewidth"] = _LW_VARIANT + 0.25 * (j // len(_VARIANT_DASHES))
        else:
            st = dict(_FALLBACK_STYLES[k % len(_FALLBACK_STYLES)])
            st["markerfacecolor"] = st["color"]
            st["linewidth"] = _LW + 0.5 * (k // len(_FALLBACK_STYLES))
            k += 1
        out[name] = st
    return out


def _line_kw(style: Mapping[str, Any], slot: int, n: int) -> dict[str, Any]:
    """Keyword arguments of ``Axes.plot`` for one observer: markers spaced evenly along the
    curve (0.3 axes diagonals apart), shifted per ``slot`` so they do not coincide."""
    return {"color": style["color"], "linestyle": style["linestyle"],
            "lw": style.get("linewidth", _LW),
            "marker": style["marker"], "markerfacecolor": style["markerfacecolor"],
            "markeredgecolor": style["color"], "markersize": 4.0, "markeredgewidth": 0.9,
            "markevery": (0.3 * slot / max(n, 1), 0.3)}


def _titles(fig, title: str | None, note: str | None) -> None:
    """The figure's title and, with ``note``, a red-boxed line above it (the title gets an
    empty first line, so that the layout keeps room for the note)."""
    if note:
        from matplotlib.transforms import offset_copy
        fig.suptitle("\n" + (title or ""))
        fig.text(0.5, 1.0, note, ha="center", va="top", fontsize=8.5, color="#A00000",
                 fontweight="bold", gid="note",
                 transform=offset_copy(fig.transFigure, fig=fig, y=-4, units="points"),
                 bbox={"boxstyle": "round,pad=0.25", "facecolor": "#FDECEC",
                       "edgecolor": "#A00000", "lw": 0.8})
    elif title:
        fig.suptitle(title)


def _figure(nrows: int, ncols: int, *, height: float, width: float = WIDTH, **kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # whole pixels, so the PNG is exactly figsize × DPI
    fig = Figure(figsize=(round(width * DPI) / DPI, round(height * DPI) / DPI), dpi=DPI,
                 layout="constrained")
    FigureCanvasAgg(fig)
    fig.get_layout_engine().set(h_pad=0.04, w_pad=0.04, hspace=0.03, wspace=0.03)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _legend_row(fig, handles, labels, *, max_cols: int = 5):
    """One legend for the whole figure, in a row (or rows) below the axes: as many columns
    (up to ``max_cols``) as fit the figure's width, measured."""
    renderer = fig.canvas.get_renderer()
    ncols = max(1, min(len(labels), max_cols))
    while True:
        leg = fig.legend(handles, labels, loc="outside lower center", ncols=ncols,
                         frameon=False, fontsize=8.5, handlelength=3.2, columnspacing=1.6)
        if ncols == 1 or leg.get_window_extent(renderer).width <= 0.96 * fig.bbox.width:
            return leg
        leg.remove()
        ncols -= 1


def _unique_handles(axes) -> tuple[list, list]:
    handles, labels = [], []
    for ax in np.ravel(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    return handles, labels


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Render ``fig`` to PNG in memory and write it atomically to ``path`` (``.png`` only).

    The PNG is ``figsize × DPI`` pixels (no tight cropping), so every figure keeps the size
    it was built with.

    Raises
    ------
    ConfigError
        ``path`` does not end in ``.png`` or its parent is a file.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ConfigError(f"figures are written as PNG; {path} must end in .png")
    if path.parent.exists() and not path.parent.is_dir():
        raise ConfigError(f"cannot write {path}: {path.parent} is a file, not a directory")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    out = atomic_write_bytes(path, buf.getvalue())
    log.info("wrote %s", out)
    return out


def _select(a: Any, index: int, ndim: int, what: str) -> np.ndarray:
    a = as_numpy(a)
    if a.ndim == ndim + 1:
        if not 0 <= index < a.shape[0]:
            raise DataError(f"{what}: trajectory index {index} out of range 0..{a.shape[0] - 1}")
        a = a[index]
    if a.ndim != ndim:
        raise DataError(f"{what} must have {ndim} (one trajectory) or {ndim + 1} (batch) "
                        f"dimensions, got shape {a.shape}")
    return a


def _estimates(xhat: Any) -> dict:
    if isinstance(xhat, Mapping):
        if not xhat:
            raise DataError("no estimate to plot")
        return dict(xhat)
    return {"estimate": xhat}


def _draw_trajectory(axes_col, t, x, xhats: Mapping, y, y_t, state_labels, y_labels):
    """One row per state (truth and estimates), then one row per measured output (two noisy
    outputs in one row hide each other); the time label under the last of these rows."""
    nx = x.shape[-1]
    styles = observer_styles(list(xhats))
    for i in range(nx):
        ax = axes_col[i]
        ax.plot(t, x[:, i], label="true state", **TRUE_STYLE)
        for j, (name, xh) in enumerate(xhats.items()):
            ax.plot(t, xh[:, i], label=display_name(name),
                    **_line_kw(styles[name], j, len(xhats)))
        ax.set_ylabel(state_labels[i])
        ax.grid(alpha=0.3)
    for i in range(y.shape[-1]):
        ax = axes_col[nx + i]
        st = OUTPUT_STYLES[i % len(OUTPUT_STYLES)]
        ax.plot(y_t, y[:, i], lw=0.8, alpha=0.85, label=f"measured {y_labels[i]}", **st)
        ax.set_ylabel(f"output {y_labels[i]}")
        ax.grid(alpha=0.3)
    axes_col[nx + y.shape[-1] - 1].set_xlabel("time t (s)")


def _draw_input(ax, u_t, u) -> None:
    """The known input, held over each step, in the row below the outputs."""
    nu = u.shape[-1]
    for i in range(nu):
        st = INPUT_STYLES[i % len(INPUT_STYLES)]
        ax.step(u_t, u[:, i], where="post", lw=1.2,
                label=f"known input $u_{i + 1}$" if nu > 1 else "known input $u$",
                color=st.get("color"), linestyle=st.get("linestyle", "-"))
    ax.set_ylabel("input" if nu > 1 else "input $u$")
    ax.set_xlabel("time t (s)")
    ax.grid(alpha=0.3)


def _check_traj(t, x, xhats, y, index):
    t = as_numpy(t).reshape(-1)
    x = _select(x, index, 2, "x")
    if x.shape[0] != t.shape[0]:
        raise DataError(f"x has {x.shape[0]} samples but t has {t.shape[0]}")
    xh = {}
    for name, val in _estimates(xhats).items():
        v = _select(val, index, 2, f"estimate {name!r}")
        if v.shape != x.shape:
            raise DataError(f"estimate {name!r} has shape {v.shape}, x has {x.shape}")
        xh[name] = v
    y = _select(y, index, 2, "y")
    if y.shape[0] not in (t.shape[0], t.shape[0] - 1):
        raise DataError(f"y has {y.shape[0]} samples; expected {t.shape[0] - 1} or "
                        f"{t.shape[0]}")
    return t, x, xh, y, t[: y.shape[0]]


def _default_y_labels(ny: int) -> list[str]:
    return [f"$y_{i + 1}$" if ny > 1 else "$y$" for i in range(ny)]


def make_trajectory_figure(t: Any, x: Any, xhat: Any, y: Any, *, index: int = 0,
                           title: str | None = None,
                           state_labels: Sequence[str] | None = None,
                           y_labels: Sequence[str] | None = None, u: Any = None,
                           note: str | None = None):
    """The figure of :func:`plot_trajectory`, not written.

    Returns
    -------
    matplotlib.figure.Figure
        ``nx + ny`` rows sharing the time axis: one per state (truth and estimates), then
        one per measured output (and the known input below them, with ``u``); the legend in
        a row below; ``note`` in a red box above the title.
    """
    t, x, xh, y, y_t = _check_traj(t, x, xhat, y, index)
    nx = x.shape[1]
    state_labels = list(state_labels or [f"$x_{i + 1}$" for i in range(nx)])
    y_labels = list(y_labels or _default_y_labels(y.shape[1]))
    if u is not None:
        u = _select(u, index, 2, "u")
        if u.shape[0] != y.shape[0]:
            raise DataError(f"u has {u.shape[0]} samples, y has {y.shape[0]}")
    ny = y.shape[1]
    rows = nx + ny + (u is not None)
    fig, axes = _figure(rows, 1, height=_ROW_HEIGHT * rows + 0.9 + 0.25 * bool(note),
                        sharex=True)
    _draw_trajectory(axes[:, 0], t, x, xh, y, y_t, state_labels, y_labels)
    if u is not None:
        axes[nx + ny - 1, 0].set_xlabel("")
        _draw_input(axes[nx + ny, 0], y_t, u)
    _legend_row(fig, *_unique_handles(axes))
    _titles(fig, title, note)
    return fig


def plot_trajectory(path: str | os.PathLike, t: Any, x: Any, xhat: Any, y: Any, *,
                    index: int = 0, title: str | None = None,
                    state_labels: Sequence[str] | None = None,
                    y_labels: Sequence[str] | None = None, u: Any = None,
                    note: str | None = None) -> Path:
    """Figs 1–2 style: each state with its estimate(s), and the noisy measurement below.

    Parameters
    ----------
    path : output ``.png``
    t : ``(K+1,)`` times (s)
    x : ``(K+1, nx)`` or a batch ``(B, K+1, nx)`` (then ``index`` picks the trajectory)
    xhat : the same shape, or a mapping ``label -> estimate`` to overlay several observers
    y : ``(K, ny)`` / ``(K+1, ny)`` or a batch thereof — the measured (noisy) output
    u : like ``y`` with ``nu`` columns, optional — the known input of a forced plant (a row
        below the outputs)
    title, state_labels, y_labels : text
    note : a line in a red box above the title (e.g. :data:`SMOKE_NOTE`)

    Returns
    -------
    pathlib.Path
        The file written.
    """
    fig = make_trajectory_figure(t, x, xhat, y, index=index, title=title,
                                 state_labels=state_labels, y_labels=y_labels, u=u,
                                 note=note)
    return save_figure(fig, path)


def make_weight_comparison_figure(panels: Mapping[str, Mapping[str, Any]], *, index: int = 0,
                                  title: str | None = None,
                                  state_labels: Sequence[str] | None = None,
                                  note: str | None = None):
    """The figure of :func:`plot_weight_comparison`, not written.

    Returns
    -------
    matplotlib.figure.Figure
        One column per panel (:data:`WIDTH` wide for up to two panels, ``WIDTH / 2`` per
        panel beyond), rows as in :func:`make_trajectory_figure`, y axes shared per row.
    """
    if not isinstance(panels, Mapping) or not panels:
        raise DataError("panels must be a non-empty mapping title -> {t, x, xhat, y}")
    cols = []
    for name, p in panels.items():
        missing = {"t", "x", "xhat", "y"} - set(p)
        if missing:
            raise DataError(f"panel {name!r} lacks {sorted(missing)}")
        cols.append((name, *_check_traj(p["t"], p["x"], p["xhat"], p["y"], index)))
    nx, ny = cols[0][2].shape[1], cols[0][4].shape[1]
    if any(c[2].shape[1] != nx for c in cols):
        raise DataError("all panels must have the same number of states")
    if any(c[4].shape[1] != ny for c in cols):
        raise DataError("all panels must have the same number of outputs")
    state_labels = list(state_labels or [f"$x_{i + 1}$" for i in range(nx)])
    fig, axes = _figure(nx + ny, len(cols),
                        height=_ROW_HEIGHT * (nx + ny) + 1.1 + 0.25 * bool(note),
                        width=max(WIDTH, WIDTH / 2 * len(cols)), sharex=True, sharey="row")
    for j, (name, t, x, xh, y, y_t) in enumerate(cols):
        _draw_trajectory(axes[:, j], t, x, xh, y, y_t, state_labels,
                         _default_y_labels(y.shape[1]))
        axes[0, j].set_title(name, fontsize=10)
    for ax in axes[:, 1:].ravel():
        ax.set_ylabel("")
    _legend_row(fig, *_unique_handles(axes))
    _titles(fig, title, note)
    return fig


def plot_weight_comparison(path: str | os.PathLike, panels: Mapping[str, Mapping[str, Any]],
                           *, index: int = 0, title: str | None = None,
                           state_labels: Sequence[str] | None = None,
                           note: str | None = None) -> Path:
    """Figs 3–4 style: one column per trained weight (e.g. ``"R = 1"``, ``"R = 1e-2"``).

    Parameters
    ----------
    path : output ``.png``
    panels : mapping column title -> ``{"t", "x", "xhat", "y"}`` (shapes as in
        :func:`plot_trajectory`; ``xhat`` may be a mapping of several estimates)
    index, title, state_labels, note : as in :func:`plot_trajectory`

    Returns
    -------
    pathlib.Path
        The file written.
    """
    fig = make_weight_comparison_figure(panels, index=index, title=title,
                                        state_labels=state_labels, note=note)
    return save_figure(fig, path)


def _finite(v: Any) -> bool:
    return v is not None and math.isfinite(v)


def _noise_text(sigma_v: float, sigma_w: float) -> str:
    """A test's noise in the figures' words: ``v ~ N(0, 0.5²), w = 0``."""
    return ((f"v ~ N(0, {sigma_v:g}²)" if sigma_v else "v = 0") + ", "
            + (f"w ~ N(0, {sigma_w:g}² I)" if sigma_w else "w = 0"))


def _test_label(name: str, protocol: Mapping[str, Any]) -> str:
    """``Test M (v ~ N(0, 0.5²), w = 0)`` when the protocol records the test's noise."""
    spec = (protocol.get("tests") or {}).get(name) if isinstance(protocol, Mapping) else None
    if not isinstance(spec, Mapping):
        return f"Test {name}"
    noise = _noise_text(float(spec.get("sigma_v", 0.0)), float(spec.get("sigma_w", 0.0)))
    return f"Test {name} ({noise})"


def _window_text(protocol: Mapping[str, Any]) -> str:
    """``t ∈ [15, 30] s``: the scoring window of the protocol, or ``""`` when not recorded."""
    win = protocol.get("t_window") if isinstance(protocol, Mapping) else None
    if not (isinstance(win, Sequence) and len(win) == 2):
        return ""
    return f"t ∈ [{float(win[0]):g}, {float(win[1]):g}] s"


def make_rmse_figure(block: Mapping[str, Any], *, tests: Sequence[str] | None = None,
                     observers: Sequence[str] | None = None, title: str | None = None,
                     log: bool | None = None, note: str | None = None):
    """The figure of :func:`plot_rmse_bars`, not written.

    Returns
    -------
    matplotlib.figure.Figure
        :data:`WIDTH` wide, one row of bars per observer (top to bottom in ``observers``
        order), one bar per test; its height grows with the number of bars so every label
        stays legible at the file's natural size. The scoring window on the RMSE axis and
        each test's noise in the legend come from ``block["protocol"]`` where it records
        them; ``note`` in a red box above the title.
    """
    tests = [k for k in block if k != "protocol"] if tests is None else list(tests)
    if not tests:
        raise DataError("the evaluation block holds no test")
    for k in tests:
        if k not in block or not isinstance(block[k], Mapping) or not block[k]:
            raise DataError(f"test {k!r} missing or empty in the evaluation block")
    if observers is None:
        observers = []
        for k in tests:
            observers += [n for n in block[k] if n not in observers]
    observers = list(observers)
    protocol = block.get("protocol") or {}
    nt = len(tests)
    height = max(2.6, 1.05 + len(observers) * (0.2 * nt + 0.14)) + 0.25 * bool(note)
    fig, axes = _figure(1, 1, height=height)
    ax = axes[0, 0]
    lows = [m["rmse_ci"][0] if m.get("rmse_ci") and _finite(m["rmse_ci"][0]) else m["rmse"]
            for k in tests for m in block[k].values() if _finite(m.get("rmse"))]
    highs = [max(m["rmse"], m["rmse_ci"][1] if m.get("rmse_ci") and _finite(m["rmse_ci"][1])
                 else m["rmse"])
             for k in tests for m in block[k].values() if _finite(m.get("rmse"))]
    if log is None:
        log = bool(lows) and min(lows) > 0 and max(highs) / min(lows) > 20
    if log and not (lows and min(lows) > 0):
        log = False
    if log:
        lo_lim = 10 ** math.floor(math.log10(min(lows)) - 0.1)
        span = math.log10(max(highs)) - math.log10(lo_lim)
        top = 10 ** (math.log10(max(highs)) + 0.04 * span)
    else:
        lo_lim = 0.0
        top = 1.05 * max(highs) if highs else 1.0
    ends = []
    group = 0.8
    bar_h = group / nt
    for j, k in enumerate(tests):
        color = _TEST_COLORS[j % len(_TEST_COLORS)]
        for i, name in enumerate(observers):
            m = block[k].get(name)
            if m is None:
                continue
            yc = i + (j - (nt - 1) / 2) * bar_h
            r = m.get("rmse")
            n_div, n_tr = m.get("diverged"), m.get("n_traj")
            div_txt = (f"{n_div}/{n_tr} diverged" if n_tr else f"{n_div} diverged") \
                if n_div else ""
            if _finite(r):
                ci = m.get("rmse_ci") or [r, r]
                err_lo = r - ci[0] if _finite(ci[0]) else 0.0
                err_hi = ci[1] - r if _finite(ci[1]) else 0.0
                ax.barh(yc, r - lo_lim, left=lo_lim, height=bar_h * 0.9, color=color,
                        xerr=[[max(err_lo, 0.0)], [max(err_hi, 0.0)]], capsize=2.5,
                        error_kw={"lw": 0.9, "ecolor": "#222222"},
                        label=_test_label(k, protocol) if i == 0 else None)
                end = max(r, ci[1]) if _finite(ci[1]) else r
                text = f"{r:.3g}" + (f"  ({div_txt})" if div_txt else "")
            else:
                ax.barh(yc, top - lo_lim, left=lo_lim, height=bar_h * 0.9, color=color,
                        alpha=0.35, hatch="///", edgecolor=color, lw=0,
                        label=_test_label(k, protocol) if i == 0 else None)
                end = top
                text = ("∞" if r is not None else "n/a") + (f"  ({div_txt})" if div_txt
                                                            else "")
            ends.append((end, ax.annotate(text, (end, yc), xytext=(3, 0),
                                          textcoords="offset points", va="center", ha="left",
                                          fontsize=7.5, color="#222222")))
    ax.set_yticks(range(len(observers)))
    ax.set_yticklabels(observers, fontsize=9)
    ax.set_ylim(len(observers) - 0.5, -0.5)
    if log:
        ax.set_xscale("log")
    ax.set_xlim(lo_lim, top)
    window = _window_text(protocol)
    ax.set_xlabel("RMSE" + (f" on {window}" if window else "") + (" (log scale)" if log else ""))
    ax.grid(axis="x", alpha=0.3, which="major")
    ax.set_axisbelow(True)
    handles, labels = ax.get_legend_handles_labels()
    _legend_row(fig, handles, labels)
    level = (protocol.get("bootstrap") or {}).get("level")
    ci = f"{100 * level:g} % bootstrap interval" if level else "bootstrap interval"
    _titles(fig, title or f"RMSE per observer (error bars: {ci})", note)
    _fit_value_labels(fig, ax, ends, lo_lim, top, log)
    return fig


def _fit_value_labels(fig, ax, ends, lo: float, top: float, log: bool) -> None:
    """Widen the RMSE axis just enough that every value label ends inside it.

    A label of width ``w`` pixels starting at the bar end ``e`` fits an axis ``W`` pixels wide
    when ``(g(e) - g(lo)) / (g(hi) - g(lo)) · W + w ≤ W`` (``g`` = log10 on a log axis), so the
    smallest such ``hi`` is set; the layout is drawn once to measure ``W`` and ``w``.
    """
    g = math.log10 if log else float
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    width = ax.get_window_extent(renderer).width
    need = 1.0
    for end, text in ends:
        w = text.get_window_extent(renderer).width + 3 * fig.dpi / 72 + 6
        if w < width:
            need = max(need, (g(end) - g(lo)) / (g(top) - g(lo)) * width / (width - w))
    span = need * (g(top) - g(lo))
    ax.set_xlim(lo, 10 ** (g(lo) + span) if log else lo + span)


def plot_rmse_bars(path: str | os.PathLike, block: Mapping[str, Any], *,
                   tests: Sequence[str] | None = None, observers: Sequence[str] | None = None,
                   title: str | None = None, log: bool | None = None,
                   note: str | None = None) -> Path:
    """Grouped horizontal bar chart of the RMSE of every observer, one bar per test.

    Error bars are the bootstrap interval ``rmse_ci``; each bar carries its value and, when
    some trajectories diverged, ``"k/N diverged"``. A non-finite RMSE is a hatched bar to the
    largest finite value labelled "∞" (a missing one "n/a").

    Parameters
    ----------
    path : output ``.png``
    block : the ``evaluation`` block ``{"M": {name: {"rmse", "rmse_ci", "diverged",
        "n_traj", ...}}, ...}``
    tests : which tests (default: every key except ``"protocol"``)
    observers : order of the bars, top to bottom (default: order of appearance in the tests)
    log : log-scale RMSE axis; default: when the finite RMSEs and intervals span more than a
        factor 20
    note : a line in a red box above the title (e.g. :data:`SMOKE_NOTE`)

    Returns
    -------
    pathlib.Path
        The file written.
    """
    fig = make_rmse_figure(block, tests=tests, observers=observers, title=title, log=log,
                           note=note)
    return save_figure(fig, path)


def make_error_norm_figure(t: Any, x: Any, estimates: Mapping[str, Any], *,
                           band: tuple[float, float] = (0.25, 0.75), title: str | None = None,
                           floor: float = 1e-6, note: str | None = None):
    """The figure of :func:`plot_error_norm`, not written.

    Returns
    -------
    matplotlib.figure.Figure
        One log-scale axis; one median curve per observer and one shaded quantile band per
        observer except the comparison-R variants ``<base>_R<weight>`` drawn with their base
        (two bands of one colour cannot be told apart); the subtitle says what the lines,
        bands and dotted variants are; ``note`` in a red box above the title.
    """
    t = as_numpy(t).reshape(-1)
    x = as_numpy(x)
    if x.ndim != 3 or x.shape[1] != t.shape[0]:
        raise DataError(f"x must be (B, K+1={t.shape[0]}, nx), got {x.shape}")
    if not isinstance(estimates, Mapping) or not estimates:
        raise DataError("estimates must be a non-empty mapping name -> (B, K+1, nx)")
    curves = {}
    for name, xh in estimates.items():
        xh = as_numpy(xh)
        if xh.shape != x.shape:
            raise DataError(f"estimate {name!r} has shape {xh.shape}, x has {x.shape}")
        with np.errstate(over="ignore", invalid="ignore"):
            e = np.sqrt(np.sum((xh - x) ** 2, axis=-1))
        e = np.where(np.isfinite(e), e, np.inf)
        curves[name] = np.clip(e, floor, 1e6)
    styles = observer_styles(list(curves))
    # comparison-R variants drawn next to their base: no band of their own
    paired = {n for n in curves if _variant(n) and _variant(n)[0] in curves}
    n_rows = math.ceil(len(curves) / 5)
    fig, axes = _figure(1, 1, height=3.9 + 0.2 * n_rows + 0.15 * bool(paired)
                        + 0.25 * bool(note))
    ax = axes[0, 0]
    for j, (name, e) in enumerate(curves.items()):
        med = np.median(e, axis=0)
        if name not in paired:
            lo, hi = np.quantile(e, band, axis=0)
            ax.fill_between(t, lo, hi, color=styles[name]["color"], alpha=0.12, lw=0)
        ax.plot(t, med, label=display_name(name), **_line_kw(styles[name], j, len(curves)))
    ax.set_yscale("log")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("estimation error |x̂ − x|")
    ax.grid(alpha=0.3, which="major")
    ax.set_xlim(t[0], t[-1])
    _legend_row(fig, *ax.get_legend_handles_labels())
    _titles(fig, title or f"error norm over {x.shape[0]} trajectories", note)
    sub = (f"lines: median over the {x.shape[0]} trajectories; bands: "
           f"{band[0] * 100:g}–{band[1] * 100:g} % quantiles")
    if paired:
        weights = sorted({_variant(n)[1] for n in paired})
        which = ("another R" if weights == ["other"] else
                 " or ".join(f"R = {w}" for w in weights if w != "other"))
        sub += (f"\ndotted, hollow markers: the same observer run with {which} instead of "
                "the run's R (no band)")
    ax.set_title(sub, fontsize=8.5, color="#444444")
    return fig


def plot_error_norm(path: str | os.PathLike, t: Any, x: Any, estimates: Mapping[str, Any], *,
                    band: tuple[float, float] = (0.25, 0.75), title: str | None = None,
                    floor: float = 1e-6, note: str | None = None) -> Path:
    """``|x̂(t) − x(t)|`` against time on a log axis: median and quantile band per observer.

    Parameters
    ----------
    path : output ``.png``
    t : ``(K+1,)``; x : ``(B, K+1, nx)``; estimates : mapping name -> ``(B, K+1, nx)``
    band : lower and upper quantiles of the shaded band (default inter-quartile)
    floor : errors are clipped below at this value for the log scale
    note : a line in a red box above the title (e.g. :data:`SMOKE_NOTE`)

    Returns
    -------
    pathlib.Path
        The file written.
    """
    fig = make_error_norm_figure(t, x, estimates, band=band, title=title, floor=floor,
                                 note=note)
    return save_figure(fig, path)


def pick_far_trajectory(x0: Any, xhat0: Any, valid: Any = None) -> int:
    """Index of the trajectory whose initial guess is farthest from the true initial state.

    ``valid`` (bool ``(B,)``, e.g. ``~plant.left_domain``) restricts the choice when any is
    True.
    """
    x0, xhat0 = as_numpy(x0), as_numpy(xhat0)
    if x0.shape != xhat0.shape or x0.ndim != 2:
        raise DataError(f"x0 {x0.shape} and xhat0 {xhat0.shape} must be equal (B, nx) shapes")
    d = np.linalg.norm(xhat0 - x0, axis=1)
    if valid is not None:
        v = as_numpy(valid).astype(bool).reshape(-1)
        if v.shape[0] != d.shape[0]:
            raise DataError("valid must have one entry per trajectory")
        if v.any():
            d = np.where(v, d, -np.inf)
    return int(np.argmax(d))


class Figures(list):
    """The paths :func:`figures_from_evaluation` wrote (a ``list`` of :class:`~pathlib.Path`),
    with ``trajectories``: file name -> ``{"test", "index", "n_traj"}`` of the one trajectory
    each single-trajectory figure draws (``index`` counted from 0), for metrics.json and the
    report."""

    def __init__(self, paths: Sequence[Path] = (), trajectories: Mapping | None = None):
        super().__init__(paths)
        self.trajectories: dict[str, dict] = dict(trajectories or {})


def _which_trajectory(i: int, n: int) -> str:
    return f"trajectory {i} (of 0–{n - 1}), the one with the farthest initial guess"


def figures_from_evaluation(result: Any, out_dir: str | os.PathLike, *,
                            system_name: str = "", trajectory_observers: Sequence[str] | None
                            = None, error_observers: Sequence[str] | None = None,
                            prefix: str = "", note: str | None = None,
                            weight_comparison: Mapping[str, str] | None = None,
                            weight_test: str = "W") -> Figures:
    """Write every figure one :func:`~kkl_casadi.evaluation.metrics.evaluate_observers` result
    allows.

    Files (in ``out_dir``): ``{prefix}trajectory_{T}.png`` for each test T (the trajectory
    with the farthest initial guess among those that stay in the domain, with the estimates of
    ``trajectory_observers``, default ``kkl_opt`` if present else the first observer),
    ``{prefix}rmse_bars.png`` and ``{prefix}error_norm_{T}.png``; with ``weight_comparison``
    (column title -> observer name, e.g. ``{"R = 1": "kkl_opt_latent", "R = 0.01":
    "kkl_opt_latent_R0.01"}``) also ``{prefix}weights_R_comparison_{weight_test}.png``, one
    column per observer, on the same trajectory as ``trajectory_{weight_test}.png``. Each
    one-trajectory figure names its trajectory index in its title; ``note`` (e.g.
    :data:`SMOKE_NOTE`) is drawn on every figure.

    Returns
    -------
    Figures
        The paths written, in order, with the trajectory of each one-trajectory figure.

    Raises
    ------
    ConfigError
        ``out_dir`` is a file, or an observer named in ``trajectory_observers`` or
        ``weight_comparison`` (or ``weight_test``) is not in the result.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"output directory {out_dir} is a file")
    block, runs = result.block, result.runs
    if weight_comparison is not None:
        if not isinstance(weight_comparison, Mapping) or not weight_comparison:
            raise ConfigError("weight_comparison must be a non-empty mapping column title -> "
                              "observer name")
        if weight_test not in runs:
            raise ConfigError(f"weight_test {weight_test!r} is not a test of the evaluation "
                              f"(have {list(runs)})")
        missing = [n for n in weight_comparison.values() if n not in runs[weight_test].estimates]
        if missing:
            raise ConfigError(f"weight_comparison: no estimates for {missing} "
                              f"(have {list(runs[weight_test].estimates)})")
    written = Figures()
    for name, run in runs.items():
        plant = run.plant
        if not run.estimates:
            raise DataError("the evaluation kept no trajectories (keep_trajectories=False)")
        names = list(run.estimates)
        sel = list(trajectory_observers or (["kkl_opt"] if "kkl_opt" in names else names[:1]))
        unknown = [s for s in sel if s not in run.estimates]
        if unknown:
            raise ConfigError(f"no estimates for {unknown} (have {names})")
        i = pick_far_trajectory(plant.x[:, 0], run.xhat0, ~plant.left_domain)
        spec = plant.test
        noise = _noise_text(spec.sigma_v, spec.sigma_w)
        path = plot_trajectory(
            out_dir / f"{prefix}trajectory_{name}.png", plant.t, plant.x,
            {s: run.estimates[s] for s in sel}, plant.y, index=i, u=plant.u, note=note,
            title=f"{system_name} — Test {name} ({noise})\n"
                  f"{_which_trajectory(i, plant.n_traj)}")
        written.append(path)
        written.trajectories[path.name] = {"test": name, "index": i, "n_traj": plant.n_traj}
        err = list(error_observers or names)
        written.append(plot_error_norm(
            out_dir / f"{prefix}error_norm_{name}.png", plant.t, plant.x,
            {s: run.estimates[s] for s in err}, note=note,
            title=f"{system_name} — Test {name} ({noise}): |x̂ − x| over {plant.n_traj} "
                  "trajectories"))
        if weight_comparison is not None and name == weight_test:
            written.append(_weight_figure(out_dir, prefix, system_name, name, run, i,
                                          weight_comparison, note))
            written.trajectories[written[-1].name] = dict(written.trajectories[path.name])
    protocol = block.get("protocol") or {}
    window = _window_text(protocol)
    level = (protocol.get("bootstrap") or {}).get("level")
    ci = f" ({100 * level:g} % CI)" if level else ""
    written.append(plot_rmse_bars(out_dir / f"{prefix}rmse_bars.png", block, note=note,
                                  title=f"{system_name} — RMSE" + (f" on {window}" if window
                                                                   else "") + ci))
    return written


def _weight_figure(out_dir: Path, prefix: str, system_name: str, test: str, run: Any,
                   index: int, columns: Mapping[str, str], note: str | None) -> Path:
    """``weights_R_comparison_{test}.png``: one column per observer of ``columns``, on the
    trajectory ``index`` of the test's run (the one of ``trajectory_{test}.png``)."""
    plant = run.plant
    panels = {title: {"t": plant.t, "x": plant.x, "xhat": {obs: run.estimates[obs]},
                      "y": plant.y} for title, obs in columns.items()}
    bases = {(_variant(o) or (o,))[0] for o in columns.values()}
    who = next(iter(bases)) if len(bases) == 1 else "observers"
    count = {1: "one weight", 2: "two weights", 3: "three weights"}.get(
        len(columns), f"{len(columns)} weights")
    title = (f"{system_name} — {who} trained with {count} R, Test {test}\n"
             f"trajectory {index} (of 0–{plant.n_traj - 1}), the same as in "
             f"{prefix}trajectory_{test}.png")
    return plot_weight_comparison(out_dir / f"{prefix}weights_R_comparison_{test}.png", panels,
                                  index=index, title=title, note=note)
