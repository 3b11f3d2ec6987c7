"""The paper's figures and the Monte-Carlo summary plots, as PNG files.

Matplotlib is used through its object API with the Agg canvas only (no pyplot state, no
display needed); every file is rendered to memory and written atomically with
:func:`kkl_casadi._io.atomic_write_bytes`.

* :func:`plot_trajectory` — Figs 1–2 of the paper: true states, estimates and the noisy
  measurement of one trajectory (Test M, observer started far from the truth).
* :func:`plot_weight_comparison` — Figs 3–4: the same trajectory under Test W for observers
  trained with different R (e.g. R = 1 left, R = 10⁻² right), side by side.
* :func:`plot_rmse_bars` — RMSE of every observer per test, bootstrap interval as error bars.
* :func:`plot_error_norm` — ``|x̂ − x|`` against time (log scale): median and inter-quartile
  band over the Monte-Carlo set, one colour per observer.
* :func:`figures_from_evaluation` — all of the above that one evaluation allows.
"""

from __future__ import annotations

import io
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..storage import atomic_write_bytes
from ..errors import ConfigError, DataError

log = logging.getLogger(__name__)

__all__ = ["figures_from_evaluation", "pick_far_trajectory", "plot_error_norm",
           "plot_rmse_bars", "plot_trajectory", "plot_weight_comparison", "save_figure"]

_DPI = 130


def _np(a: Any) -> np.ndarray:
    try:
        import torch
        if isinstance(a, torch.Tensor):
            return a.detach().cpu().double().numpy()
    except ImportError:  # pragma: no cover
        pass
    return np.asarray(a, dtype=np.float64)


def _figure(nrows: int, ncols: int, *, width: float, height: float, **kw):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Render ``fig`` to PNG in memory and write it atomically to ``path`` (``.png`` only)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ConfigError(f"figures are written as PNG; {path} must end in .png")
    if path.parent.exists() and not path.parent.is_dir():
        raise ConfigError(f"cannot write {path}: {path.parent} is a file, not a directory")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    out = atomic_write_bytes(path, buf.getvalue())
    log.info("wrote %s", out)
    return out


def _select(a: Any, index: int, ndim: int, what: str) -> np.ndarray:
    a = _np(a)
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


def _draw_trajectory(axes_col, t, x, xhats: Mapping, y, y_t, state_labels, y_labels,
                     show_legend: bool):
    nx = x.shape[-1]
    colors = ["C1", "C2", "C3", "C4", "C5", "C6", "C7"]
    for i in range(nx):
        ax = axes_col[i]
        ax.plot(t, x[:, i], color="k", lw=1.6, label="true state")
        for j, (name, xh) in enumerate(xhats.items()):
            ax.plot(t, xh[:, i], color=colors[j % len(colors)], lw=1.2, ls="--", label=name)
        ax.set_ylabel(state_labels[i])
        ax.grid(alpha=0.3)
        if show_legend and i == 0:
            ax.legend(loc="upper right", fontsize=8)
    ax = axes_col[nx]
    for i in range(y.shape[-1]):
        ax.plot(y_t, y[:, i], color="C0", lw=0.6, alpha=0.8, label=f"measured {y_labels[i]}")
    ax.set_ylabel("output y")
    ax.set_xlabel("time t (s)")
    ax.grid(alpha=0.3)
    if show_legend:
        ax.legend(loc="upper right", fontsize=8)


def _check_traj(t, x, xhats, y, index):
    t = _np(t).reshape(-1)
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


def plot_trajectory(path: str | os.PathLike, t: Any, x: Any, xhat: Any, y: Any, *,
                    index: int = 0, title: str | None = None,
                    state_labels: Sequence[str] | None = None,
                    y_labels: Sequence[str] | None = None) -> Path:
    """Figs 1–2 style: each state with its estimate(s), and the noisy measurement below.

    Parameters
    ----------
    path : output ``.png``
    t : ``(K+1,)`` times (s)
    x : ``(K+1, nx)`` or a batch ``(B, K+1, nx)`` (then ``index`` picks the trajectory)
    xhat : the same shape, or a mapping ``label -> estimate`` to overlay several observers
    y : ``(K, ny)`` / ``(K+1, ny)`` or a batch thereof — the measured (noisy) output
    title, state_labels, y_labels : text
    """
    t, x, xh, y, y_t = _check_traj(t, x, xhat, y, index)
    nx = x.shape[1]
    state_labels = list(state_labels or [f"$x_{i + 1}$" for i in range(nx)])
    y_labels = list(y_labels or [f"$y_{i + 1}$" if y.shape[1] > 1 else "$y$"
                                 for i in range(y.shape[1])])
    fig, axes = _figure(nx + 1, 1, width=7.0, height=1.9 * (nx + 1), sharex=True)
    _draw_trajectory(axes[:, 0], t, x, xh, y, y_t, state_labels, y_labels, True)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_weight_comparison(path: str | os.PathLike, panels: Mapping[str, Mapping[str, Any]],
                           *, index: int = 0, title: str | None = None,
                           state_labels: Sequence[str] | None = None) -> Path:
    """Figs 3–4 style: one column per trained weight (e.g. ``"R = 1"``, ``"R = 1e-2"``).

    Parameters
    ----------
    panels : mapping column title -> ``{"t", "x", "xhat", "y"}`` (shapes as in
        :func:`plot_trajectory`; ``xhat`` may be a mapping of several estimates)
    """
    if not isinstance(panels, Mapping) or not panels:
        raise DataError("panels must be a non-empty mapping title -> {t, x, xhat, y}")
    cols = []
    for name, p in panels.items():
        missing = {"t", "x", "xhat", "y"} - set(p)
        if missing:
            raise DataError(f"panel {name!r} lacks {sorted(missing)}")
        cols.append((name, *_check_traj(p["t"], p["x"], p["xhat"], p["y"], index)))
    nx = cols[0][2].shape[1]
    if any(c[2].shape[1] != nx for c in cols):
        raise DataError("all panels must have the same number of states")
    state_labels = list(state_labels or [f"$x_{i + 1}$" for i in range(nx)])
    fig, axes = _figure(nx + 1, len(cols), width=5.0 * len(cols), height=1.9 * (nx + 1),
                        sharex=True, sharey="row")
    for j, (name, t, x, xh, y, y_t) in enumerate(cols):
        ylab = [f"$y_{i + 1}$" if y.shape[1] > 1 else "$y$" for i in range(y.shape[1])]
        _draw_trajectory(axes[:, j], t, x, xh, y, y_t, state_labels, ylab, j == 0)
        axes[0, j].set_title(name)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def plot_rmse_bars(path: str | os.PathLike, block: Mapping[str, Any], *,
                   tests: Sequence[str] | None = None, observers: Sequence[str] | None = None,
                   title: str | None = None, log: bool | None = None) -> Path:
    """Grouped bar chart of the RMSE of every observer, one group per test.

    Error bars are the bootstrap interval ``rmse_ci``; diverged or non-finite RMSEs are drawn as
    a hatched bar at the top of the axis with the label "inf".

    Parameters
    ----------
    block : the ``evaluation`` block ``{"M": {name: {"rmse", "rmse_ci", ...}}, ...}``
    tests : which tests (default: every key except ``"protocol"``)
    observers : order of the bars (default: order of the first test)
    log : log-scale RMSE axis; default: when the finite RMSEs span more than a factor 20
    """
    tests = [k for k in block if k != "protocol"] if tests is None else list(tests)
    if not tests:
        raise DataError("the evaluation block holds no test")
    for k in tests:
        if k not in block or not isinstance(block[k], Mapping) or not block[k]:
            raise DataError(f"test {k!r} missing or empty in the evaluation block")
    observers = list(observers or block[tests[0]].keys())
    fig, axes = _figure(1, 1, width=max(5.0, 1.1 * len(observers) * len(tests) + 2), height=3.8)
    ax = axes[0, 0]
    width = 0.8 / len(tests)
    finite = [m["rmse"] for k in tests for m in block[k].values()
              if m.get("rmse") is not None and np.isfinite(m["rmse"])]
    top = 1.15 * max(finite) if finite else 1.0
    for j, k in enumerate(tests):
        xs, hs, lo, hi, bad = [], [], [], [], []
        for i, name in enumerate(observers):
            m = block[k].get(name)
            if m is None:
                continue
            r = m.get("rmse")
            ok = r is not None and np.isfinite(r)
            ci = m.get("rmse_ci") or [r, r]
            xs.append(i + (j - (len(tests) - 1) / 2) * width)
            hs.append(r if ok else top)
            bad.append(not ok)
            lo.append(max(0.0, r - ci[0]) if ok and ci[0] is not None else 0.0)
            hi.append(max(0.0, ci[1] - r) if ok and ci[1] is not None and np.isfinite(ci[1])
                      else 0.0)
        bars = ax.bar(xs, hs, width=width * 0.95, yerr=[lo, hi], capsize=3, color=f"C{j}",
                      label=f"Test {k}", error_kw={"lw": 1})
        for b, isbad in zip(bars, bad):
            if isbad:
                b.set_hatch("//")
                b.set_alpha(0.5)
                ax.text(b.get_x() + b.get_width() / 2, top, "inf", ha="center", va="bottom",
                        fontsize=8)
    ax.set_xticks(range(len(observers)))
    ax.set_xticklabels(observers, rotation=20, ha="right")
    ax.set_ylabel("RMSE on t ∈ [15, 30] s")
    if log is None:
        log = bool(finite) and min(finite) > 0 and max(finite) / min(finite) > 20
    if log:
        ax.set_yscale("log")
        ax.set_ylim(0.5 * min(finite), top * 2.0)
    else:
        ax.set_ylim(0, top * 1.1)
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    ax.set_title(title or "RMSE per observer (bars: 95 % bootstrap interval)")
    return save_figure(fig, path)


def plot_error_norm(path: str | os.PathLike, t: Any, x: Any, estimates: Mapping[str, Any], *,
                    band: tuple[float, float] = (0.25, 0.75), title: str | None = None,
                    floor: float = 1e-6) -> Path:
    """``|x̂(t) − x(t)|`` against time on a log axis: median and quantile band per observer.

    Parameters
    ----------
    t : ``(K+1,)``; x : ``(B, K+1, nx)``; estimates : mapping name -> ``(B, K+1, nx)``
    band : lower and upper quantiles of the shaded band (default inter-quartile)
    floor : errors are clipped below at this value for the log scale
    """
    t = _np(t).reshape(-1)
    x = _np(x)
    if x.ndim != 3 or x.shape[1] != t.shape[0]:
        raise DataError(f"x must be (B, K+1={t.shape[0]}, nx), got {x.shape}")
    if not isinstance(estimates, Mapping) or not estimates:
        raise DataError("estimates must be a non-empty mapping name -> (B, K+1, nx)")
    fig, axes = _figure(1, 1, width=7.0, height=4.0)
    ax = axes[0, 0]
    for j, (name, xh) in enumerate(estimates.items()):
        xh = _np(xh)
        if xh.shape != x.shape:
            raise DataError(f"estimate {name!r} has shape {xh.shape}, x has {x.shape}")
        with np.errstate(over="ignore", invalid="ignore"):
            e = np.sqrt(np.sum((xh - x) ** 2, axis=-1))
        e = np.where(np.isfinite(e), e, np.inf)
        e = np.clip(e, floor, 1e6)
        med = np.median(e, axis=0)
        lo, hi = np.quantile(e, band, axis=0)
        ax.plot(t, med, color=f"C{j}", lw=1.3, label=f"{name} (median)")
        ax.fill_between(t, lo, hi, color=f"C{j}", alpha=0.2, lw=0)
    ax.set_yscale("log")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("estimation error |x̂ − x|")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title or f"error norm over {x.shape[0]} trajectories "
                 f"(band: {int(band[0] * 100)}–{int(band[1] * 100)} % quantiles)")
    return save_figure(fig, path)


def pick_far_trajectory(x0: Any, xhat0: Any, valid: Any = None) -> int:
    """Index of the trajectory whose initial guess is farthest from the true initial state.

    ``valid`` (bool ``(B,)``, e.g. ``~plant.left_domain``) restricts the choice when any is
    True.
    """
    x0, xhat0 = _np(x0), _np(xhat0)
    if x0.shape != xhat0.shape or x0.ndim != 2:
        raise DataError(f"x0 {x0.shape} and xhat0 {xhat0.shape} must be equal (B, nx) shapes")
    d = np.linalg.norm(xhat0 - x0, axis=1)
    if valid is not None:
        v = _np(valid).astype(bool).reshape(-1)
        if v.shape[0] != d.shape[0]:
            raise DataError("valid must have one entry per trajectory")
        if v.any():
            d = np.where(v, d, -np.inf)
    return int(np.argmax(d))


def figures_from_evaluation(result: Any, out_dir: str | os.PathLike, *,
                            system_name: str = "", trajectory_observers: Sequence[str] | None
                            = None, error_observers: Sequence[str] | None = None,
                            prefix: str = "") -> list[Path]:
    """Write every figure one :func:`~kkl_casadi.metrics.evaluate_observers` result allows.

    Files (in ``out_dir``): ``{prefix}trajectory_{T}.png`` for each test T (the trajectory
    with the farthest initial guess among those that stay in the domain, with the estimates of
    ``trajectory_observers``, default ``kkl_opt`` if present else the first observer),
    ``{prefix}rmse_bars.png`` and ``{prefix}error_norm_{T}.png``.

    Returns the list of paths written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"output directory {out_dir} is a file")
    block, runs = result.block, result.runs
    written = []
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
        noise = (f"v ~ N(0, {spec.sigma_v:g}²)" if spec.sigma_v else "v = 0") + ", " + (
            f"w ~ N(0, {spec.sigma_w:g}² I)" if spec.sigma_w else "w = 0")
        written.append(plot_trajectory(
            out_dir / f"{prefix}trajectory_{name}.png", plant.t, plant.x,
            {s: run.estimates[s] for s in sel}, plant.y, index=i,
            title=f"{system_name} — Test {name} ({noise}), trajectory {i}"))
        err = list(error_observers or names)
        written.append(plot_error_norm(
            out_dir / f"{prefix}error_norm_{name}.png", plant.t, plant.x,
            {s: run.estimates[s] for s in err},
            title=f"{system_name} — Test {name}: |x̂ − x| over {plant.n_traj} trajectories"))
    written.append(plot_rmse_bars(out_dir / f"{prefix}rmse_bars.png", block,
                                  title=f"{system_name} — RMSE on t ∈ [15, 30] s (95 % CI)"))
    return written
