"""``kkl-casadi estimate``: a run's observers on recorded measurements.

:func:`estimate` runs every trained observer of a run folder (or a mapping of observers) and
the run's baselines (``ekf``, ``ukf``, ``pgain``, with the run's Q and R) on one recording, at
its own sample times; :func:`estimate_file` does the same for a CSV file and writes
``estimates.csv``, ``estimate.json``, ``estimate.png`` and ``report.md``
(:mod:`kkl_casadi.evaluation.recorded` holds the pieces: the checks, the initial guess, the
online unwrapping of measured angles, the scores modulo 2π).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .._version import __version__
from ..errors import CheckpointError, ConfigError, DataError
from ..evaluation.recorded import (Estimates, check_recording, check_window, run_recording,
                                   score)
from ..observer import Observer
from ..options import LEARNED, canonical_variant
from ..storage import (atomic_write_bytes, atomic_write_json, atomic_write_text,
                       check_output_dir, make_output_dir)
from .folders import read_run_json

log = logging.getLogger(__name__)

__all__ = ["BASELINES", "estimate", "estimate_file", "observers_of_run", "read_csv"]

#: The baselines run beside the learned observers (the run's Q, R and S₀ = I).
BASELINES = ("ekf", "ukf", "pgain")
#: The files :func:`estimate_file` writes (a folder holding another file is refused).
FILES = ("estimates.csv", "estimate.json", "estimate.png", "report.md")


def observers_of_run(run_dir, *, variant: str = "all", system: Any = None,
                     device: str = "cpu") -> tuple[Any, dict, dict]:
    """The system, the observers (learned variants, then :data:`BASELINES`) and the run.json
    of a run folder.

    ``variant`` is ``"all"`` (every variant whose checkpoint the run holds) or one variant
    name.  Refused with a one-line :class:`CheckpointError` or :class:`ConfigError`: a folder
    without run.json, a model other than the run's, a missing checkpoint.
    """
    from ..kkl.checkpoint import observer_path
    from ..systems import get_system
    from .pipeline import _another_model, _baselines, _load_all
    run_dir = Path(run_dir)
    cfg = read_run_json(run_dir) if run_dir.is_dir() else None
    if cfg is None:
        raise CheckpointError(f"{run_dir} holds no run.json: give the output folder of "
                              "`kkl-casadi run`")
    missing = [k for k in ("Q", "R") if k not in cfg]
    if missing:
        raise CheckpointError(f"{run_dir}/run.json records no {', '.join(missing)}: it was "
                              "not written by `kkl-casadi run`")
    if system is None:
        if cfg.get("system") is None:
            raise ConfigError("the run was made from a SymbolicSystem object; pass system=")
        system = get_system(cfg["system"])
    if system.fingerprint != cfg.get("fingerprint"):
        raise CheckpointError(_another_model(run_dir, cfg, system, cfg.get("system")))
    if variant == "all":
        names = [n for n in LEARNED if observer_path(run_dir / "stage2", n).is_file()]
        if not names:
            raise CheckpointError(f"{run_dir}/stage2 holds no trained observer: let the "
                                  "`kkl-casadi run` of this folder finish")
    else:
        names = [canonical_variant(variant, learned=True)]
        if not observer_path(run_dir / "stage2", names[0]).is_file():
            raise CheckpointError(f"{run_dir}/stage2 holds no {names[0]} observer: choose "
                                  "--variant all or one the run trained")
    info, observers = _load_all(system, run_dir, names, device)
    refs = _baselines(system, info, np.asarray(cfg["Q"], float), np.asarray(cfg["R"], float))
    observers.update({n: refs[n] for n in BASELINES})
    return system, observers, cfg


def _system_of(observers: Mapping[str, Any]):
    for obs in observers.values():
        s = getattr(obs, "system", None)
        if s is not None and hasattr(s, "state_names"):
            return s
    return None


def estimate(run_dir_or_observers, t, y, u=None, x0=None, *, system: Any = None,
             variant: str = "all", reference: Mapping[str, Any] | None = None,
             window: tuple | None = None, device: str = "cpu",
             progress: bool = False) -> Estimates:
    """Run a run's observers (or the given ones) on one recording.

    Parameters
    ----------
    run_dir_or_observers : path or mapping name -> Observer
        A folder written by ``kkl-casadi run`` (its learned observers and the baselines
        ``ekf``, ``ukf``, ``pgain`` with the run's Q, R), or the observers themselves.
    t : (N,) array or tensor
        The recorded sample times, strictly increasing; the steps may vary (each observer
        steps by ``numpy.diff(t)``; no sample period is assumed).
    y : (N, ny) array or tensor
        The measurements (one column per output; (N,) for one output).
    u : (N, nu) array, optional
        The known input of a system with inputs (``u_k`` held until the next sample).
    x0 : (nx,) array, optional
        The initial guess at ``t[0]``; default the states an output measures taken from
        ``y[0]``, the others from ``system.guess`` (the plant's documented rest; the centre of
        its initial box unless the system sets one).
    system : SymbolicSystem, optional
        The model; default the run's (or that of the observers).
    variant : str
        ``"all"`` or one learned variant of the run.
    reference : mapping state name -> (N,) array, optional
        Recorded states to score the estimates against (:func:`~kkl_casadi.evaluation.
        recorded.score`); the result's ``scores``.
    window : (t0, t1), optional
        The scoring window; default ``t[0] + 2`` s to the end.

    Returns
    -------
    Estimates
        ``xhat[name]`` ``(N, nx)`` per observer, ``time``, ``y`` (measured angles unwrapped),
        ``x0``, ``warnings``, ``diverged``; and ``scores`` (a dict) when ``reference`` is given.
    """
    if isinstance(run_dir_or_observers, Mapping):
        observers = dict(run_dir_or_observers)
        bad = [n for n, o in observers.items() if not isinstance(o, Observer)]
        if bad:
            raise ConfigError(f"{bad} are not observers (kkl_casadi.Observer)")
        system = system or _system_of(observers)
        if system is None:
            raise ConfigError("pass system=: none of the observers names its system")
    else:
        system, observers, _ = observers_of_run(run_dir_or_observers, variant=variant,
                                                system=system, device=device)
    est = run_recording(system, observers, t, y, u, x0, device=device, progress=progress)
    for w in est.warnings:
        log.warning("%s", w)
    if est.diverged:
        log.warning("diverged on this recording: %s", ", ".join(est.diverged))
    est.scores = score(est, reference, window) if reference else None
    return est


# ----------------------------------------------------------------------------- the file form
def read_csv(path) -> tuple[list[str], np.ndarray]:
    """The header and the numbers of a CSV file (comma separated, one header line of column
    names); one-line errors for a missing file, no header, a ragged row, a word or a blank
    where a number belongs."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")    # a spreadsheet's byte-order mark too
    except FileNotFoundError:
        raise DataError(f"--data {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"--data {path}: cannot read it ({exc})") from None
    reader = csv.reader(io.StringIO(text))
    numbered = [(reader.line_num, r) for r in reader]
    kept = [(n, r) for n, r in numbered if r and any(c.strip() for c in r)]
    lines = [n for n, _ in kept]
    rows = [r for _, r in kept]
    if len(rows) < 3:
        raise DataError(f"--data {path}: need a header line and at least 2 samples, got "
                        f"{len(rows)} line(s)")
    header = [c.strip() for c in rows[0]]
    if all(_is_number(c) for c in header):
        raise DataError(f"--data {path}: the first line must name the columns (e.g. "
                        "time,theta,alpha); it holds numbers")
    if len(set(header)) != len(header):
        raise DataError(f"--data {path}: repeated column names in the header {header}")
    data = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise DataError(f"--data {path}: line {lines[i + 1]} has {len(row)} fields, the "
                            f"header {len(header)}")
        for j, c in enumerate(row):
            try:
                data[i, j] = float(c)
            except ValueError:
                raise DataError(f"--data {path}: line {lines[i + 1]}, column {header[j]!r}: "
                                f"{c.strip()!r} is not a number") from None
    return header, data


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _columns(header: list[str], given: Sequence[str] | None, default: Sequence[str],
             flag: str, what: str, path: Path) -> list[int]:
    names = list(default) if given is None else list(given)
    missing = [n for n in names if n not in header]
    if missing:
        hint = (f"name them with {flag} COL,..." if given is None
                else "check the spelling")
        raise DataError(f"--data {path.name}: no column {', '.join(map(repr, missing))} for "
                        f"the {what} (columns: {', '.join(header)}); {hint}")
    return [header.index(n) for n in names]


def parse_window(text: str | None) -> tuple | None:
    """``"T0:T1"`` (either side may be empty) as ``(t0 or None, t1 or None)``."""
    if text is None:
        return None
    lo, sep, hi = str(text).partition(":")
    try:
        if not sep:
            raise ValueError
        return (float(lo) if lo.strip() else None, float(hi) if hi.strip() else None)
    except ValueError:
        raise ConfigError(f"--window must be T0:T1 in seconds (e.g. 5:16 or 5:), got "
                          f"{text!r}") from None


def estimate_file(run_dir, data, *, variant: str = "all", time: str | None = None,
                  y: Sequence[str] | None = None, u: Sequence[str] | None = None,
                  reference: Sequence[str] | None = None, window=None, out=None,
                  x0=None, device: str = "cpu", progress: bool = False) -> dict:
    """``kkl-casadi estimate``: :func:`estimate` on a CSV file, with the files written.

    Columns: ``time`` (default ``time``, else ``t``), the outputs ``y`` (default the system's
    ``output_names``), the inputs ``u`` (default ``input_names``), the references (default
    every column named like a state; ``STATE=COLUMN`` for another column name).  ``window``
    ``(t0, t1)`` or ``"T0:T1"``; ``out`` default ``RUN_DIR/estimate_<file stem>``.
    Everything is checked before anything is written; the folder ``out`` may hold only an
    earlier estimate's files.

    Returns the contents of ``estimate.json``.
    """
    run_dir, data = Path(run_dir), Path(data)
    out = Path(out) if out is not None else run_dir / f"estimate_{data.stem}"
    check_output_dir(out)
    if out.is_dir():
        other = sorted(p.name for p in out.iterdir() if p.name not in FILES)
        if other:
            raise ConfigError(f"--out {out} holds other files ({', '.join(other[:3])}"
                              f"{', ...' if len(other) > 3 else ''}): give an empty folder "
                              "or one an earlier estimate wrote")
    header, table = read_csv(data)
    system, observers, cfg = observers_of_run(run_dir, variant=variant, device=device)
    if time is None:
        (it,) = _columns(header, None, ["t" if "t" in header and "time" not in header
                                        else "time"], "--time",
                         "time", data)
    else:
        (it,) = _columns(header, [time], [], "--time", "time", data)
    iy = _columns(header, y, system.output_names, "--y", "outputs", data)
    if len(iy) != system.ny:
        raise ConfigError(f"--y names {len(iy)} column(s); {system.name} has {system.ny} "
                          f"output(s) ({', '.join(system.output_names)})")
    iu = None
    if system.nu:
        iu = _columns(header, u, system.input_names, "--u", "inputs", data)
        if len(iu) != system.nu:
            raise ConfigError(f"--u names {len(iu)} column(s); {system.name} has {system.nu} "
                              f"input(s) ({', '.join(system.input_names)})")
    elif u:
        raise ConfigError(f"{system.name} has no inputs; drop --u")
    if reference is None:
        ref_cols = {n: n for n in system.state_names if n in header}
    else:   # STATE or STATE=COLUMN
        ref_cols = dict((r.split("=", 1) if "=" in r else (r, r)) for r in reference)
        bad = [n for n in ref_cols if n not in system.state_names]
        if bad:
            raise ConfigError(f"--reference {', '.join(bad)}: not a state of {system.name} "
                              f"(states: {', '.join(system.state_names)}); write STATE or "
                              "STATE=COLUMN")
        _columns(header, list(ref_cols.values()), [], "--reference", "references", data)
    t = table[:, it]
    win = parse_window(window) if isinstance(window, str) or window is None else window
    check_recording(system, t, table[:, iy], None if iu is None else table[:, iu])
    if ref_cols:                       # scored only against references
        check_window(t, win)
    if x0 is not None:
        try:
            x0 = np.asarray(x0, dtype=float)
        except (TypeError, ValueError):
            raise DataError(f"x0 must be {system.nx} numbers, got {x0!r}") from None
    refs = {n: table[:, header.index(c)] for n, c in ref_cols.items()}
    if refs:
        bad = [n for n, v in refs.items() if not np.all(np.isfinite(v))]
        if bad:
            k = int(np.flatnonzero(~np.isfinite(refs[bad[0]]))[0])
            raise DataError(f"--data {data.name}: column {bad[0]!r} is not finite at line "
                            f"{k + 2}: drop or fill the missing samples first")
    log.info("estimate %s on %s: %d samples, t from %g to %g s, %d observers", run_dir,
             data.name, t.size, t[0], t[-1], len(observers))
    est = estimate(observers, t, table[:, iy], None if iu is None else table[:, iu], x0,
                   system=system, reference=refs or None, window=win, device=device,
                   progress=progress)
    record = _record(est, system, cfg, run_dir, data, refs)
    record["out"] = str(out)
    csv_text = _estimates_csv(est, system)
    png = _figure(est, system, refs, record)
    made = make_output_dir(out)
    try:
        atomic_write_text(out / "estimates.csv", csv_text)
        atomic_write_json(out / "estimate.json", record)
        atomic_write_bytes(out / "estimate.png", png)
        atomic_write_text(out / "report.md", _report(record))
    except BaseException:
        for p in made[::-1]:
            for f in FILES:
                (p / f).unlink(missing_ok=True)
            p.rmdir()
        raise
    log.info("estimates of %s written to %s", data.name, out)
    return record


def _record(est: Estimates, system, cfg: dict, run_dir: Path, data: Path, refs) -> dict:
    from ..evaluation.yardstick import LEARNED
    steps = np.diff(est.time)
    rec = {
        "kkl_casadi_version": __version__, "run_dir": str(run_dir), "data": str(data),
        "system": system.name, "observers": list(est.xhat), "n_samples": int(est.time.size),
        "time": [float(est.time[0]), float(est.time[-1])],
        "steps": {"min": float(steps.min()), "median": float(np.median(steps)),
                  "max": float(steps.max())},
        "x0": dict(zip(system.state_names, map(float, est.x0))),
        "periodic": [system.state_names[j] for j in est.periodic],
        "Q": cfg.get("Q"), "R": cfg.get("R"),
        "references": list(refs), "diverged": list(est.diverged),
        "warnings": list(est.warnings),
    }
    if est.scores:
        rec.update({k: est.scores[k] for k in ("window", "n_samples", "rmse", "max_error",
                                              "held", "hold")})
        rec["n_window"] = rec.pop("n_samples")
        rec["n_samples"] = int(est.time.size)
        # the better filter per reference, and each learned observer's ratio to it
        best = {}
        for name in refs:
            vals = {f: est.scores["rmse"][f][name] for f in ("ekf", "ukf")
                    if f in est.scores["rmse"] and est.scores["rmse"][f][name] is not None}
            if vals:
                f = min(vals, key=vals.get)
                best[name] = {"filter": f, "rmse": vals[f], "ratios": {
                    o: (None if est.scores["rmse"][o][name] is None or vals[f] == 0 else
                        est.scores["rmse"][o][name] / vals[f])
                    for o in est.xhat if o in LEARNED}}
        rec["yardstick"] = best
    return rec


def _estimates_csv(est: Estimates, system) -> str:
    cols = ["time", *system.output_names]
    blocks = [est.time[:, None], est.y]
    for name, xh in est.xhat.items():
        cols += [f"{name}:{s}" for s in system.state_names]
        blocks.append(xh)
    table = np.hstack(blocks)
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    np.savetxt(buf, table, delimiter=",", fmt="%.10g")
    return buf.getvalue()


def _figure(est: Estimates, system, refs, record) -> bytes:
    """Measured, estimated and reference signals, one panel per state."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ..evaluation.recorded import measured_states, state_error
    nx = system.nx
    fig, axes = plt.subplots(nx, 1, figsize=(9, 2.0 * nx + 0.8), sharex=True, squeeze=False)
    meas = {j: i for i, j in measured_states(system).items()}
    cmap = plt.get_cmap("tab10")
    for j, ax in enumerate(axes[:, 0]):
        name = system.state_names[j]
        ref = refs.get(name)
        shown = None
        if ref is not None:
            shown = ref
            live = [o for o in est.xhat if o not in est.diverged]
            if j in est.periodic and live:   # drawn on the branch of a converged estimate
                base = est.xhat[live[0]][:, j]
                shown = base - state_error(base, ref, True)
            ax.plot(est.time, shown, color="k", lw=2.2, label=f"{name} (recorded)")
        elif j in meas:
            ax.plot(est.time, est.y[:, meas[j]], color="k", lw=2.2,
                    label=f"{system.output_names[meas[j]]} (measured)")
        for c, (obs, xh) in enumerate(est.xhat.items()):
            if obs in est.diverged:
                continue
            style = "--" if obs in BASELINES else "-"
            ax.plot(est.time, xh[:, j], style, lw=1.0, color=cmap(c % 10), label=obs)
        shown_ref = (shown if ref is not None else
                     est.y[:, meas[j]] if j in meas else None)
        if shown_ref is not None:      # the recorded range, with room: an estimate far off
            lo, hi = float(np.min(shown_ref)), float(np.max(shown_ref))   # leaves the panel
            pad = 0.5 * max(hi - lo, 1e-3)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    if record.get("window"):
        for ax in axes[:, 0]:
            ax.axvline(record["window"][0], color="0.5", lw=0.8, ls=":")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(f"{system.name} on {Path(record['data']).name}: estimates from the recorded "
                 f"{', '.join(system.output_names)}", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.965),
               ncol=min(len(labels), 5), fontsize=8, frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _fmt(v) -> str:
    return "—" if v is None else (f"{v:.4g}" if isinstance(v, float) and math.isfinite(v)
                                  else str(v))


def _report(rec: dict) -> str:
    lines = [f"# Estimates of {rec['system']} on {Path(rec['data']).name}", "",
             f"Run folder `{rec['run_dir']}`; {rec['n_samples']} samples from "
             f"t = {rec['time'][0]:.4g} to {rec['time'][1]:.4g} s, steps "
             f"{rec['steps']['min']:.4g} to {rec['steps']['max']:.4g} s (median "
             f"{rec['steps']['median']:.4g}); every observer steps by the recorded times.",
             "", "Initial guess: " + ", ".join(f"{k} = {v:.4g}" for k, v in rec["x0"].items())
             + ".", ""]
    if rec.get("rmse"):
        refs = rec["references"]
        w = rec["window"]
        lines += [f"RMSE over t in [{w[0]:.4g}, {w[1]:.4g}] s ({rec['n_window']} samples"
                  + (f"; {', '.join(rec['periodic'])} modulo 2π" if rec["periodic"] else "")
                  + "):", "", "| observer | " + " | ".join(refs) + " |",
                  "|---|" + "---|" * len(refs)]
        for obs in rec["observers"]:
            lines.append(f"| {obs} | " + " | ".join(_fmt(rec["rmse"][obs][r]) for r in refs)
                         + " |")
        lines.append("")
        for r, y in rec.get("yardstick", {}).items():
            ratios = ", ".join(f"{o} {_fmt(v)}" for o, v in y["ratios"].items())
            lines.append(f"- {r}: the better filter is {y['filter']} ({_fmt(y['rmse'])}); "
                         f"learned / {y['filter']}: {ratios or 'no learned observer'}")
        lines.append("")
    if rec["diverged"]:
        lines += [f"Diverged: {', '.join(rec['diverged'])}.", ""]
    for w in rec["warnings"]:
        lines.append(f"Warning: {w}")
    lines += ["", "Files: `estimates.csv` (time, the measured outputs, then "
              "`OBSERVER:STATE` columns), `estimate.json`, `estimate.png`.", ""]
    return "\n".join(lines)
