"""What every benchmark needs: a run directory, the ratio to a yardstick, timing, threads, flags.

The scripts of ``benchmarks/`` import it as ``from common import ...`` (Python puts a script's
own folder first on ``sys.path``); those of ``benchmarks/experiments/`` put this folder on
``sys.path`` first.  Nothing here is part of the library: it uses only its public names.

Runs
    :func:`load_run` reads a ``kkl-casadi run`` directory (``run.json``, ``metrics.json``, the
    plant, Q, R, seed, preset); :func:`read_metrics` only its ``metrics.json``;
    :func:`load_learned`, :func:`load_stage1` and :func:`baselines` load the observers;
    :func:`stage1_info_inv` makes a stage-1 ``P̂⁻¹`` for the stage-2 benchmarks.

Ratios — the one divergence rule
    :func:`best_over_yardstick` is the only place a benchmark divides an RMSE by another
    observer's (the EKF's, as a rule).  An RMSE is over all trajectories of the test (the
    protocol's).  The best observer is the one of ``learned`` with the lowest finite RMSE on
    the test ``pick`` (default: the same test).  If the yardstick diverged on any trajectory
    (``diverged > 0``) or its RMSE is not a positive finite number, the ratio is **None**, with
    the reason; it is never a division by ``inf`` printed as 0.0.  Beside it, ``ratio_finite``
    is the same RMSE over the yardstick's RMSE on its non-diverged trajectories only
    (``rmse_finite``; equal to ``ratio`` when it diverged nowhere).  :func:`format_ratio` prints
    ``ratio``, or else ``ratio_finite`` marked ``f<k>`` (k: the yardstick's diverged
    trajectories), or ``—``; :func:`rmse_cell` prints one observer's RMSE by the same rule.

Timing and threads
    :func:`timed` (``with timed() as t: ...; t.seconds``), :func:`best_time`,
    :func:`median_per_call`; :func:`pin_threads` sets torch's thread count and
    ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` (inherited by worker processes).

Flags
    :func:`arguments` is the parser every script starts from (description from its docstring;
    ``--seed``, ``--threads``, ``--json`` where asked); :func:`add_run_argument` adds ``--run``.

Run:  nothing to run; ``python -c "import common"`` from ``benchmarks/`` checks it imports.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

#: the learned observers of a run (kkl_casadi.options.LEARNED), in the order tables print them
LEARNED = ("kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "kkl_regress")
#: the stage-2 trainings among them (a NodeREN or fixed linear φ̂ on a stage-1 result)
STAGE2_VARIANTS = tuple(n for n in LEARNED if n != "kkl_regress")
#: the filters that compete for the yardstick (kkl_casadi.evaluation.yardstick.FILTERS)
FILTERS = ("ekf", "ukf", "ekf_ct")
#: the tests of a run: the protocol's M and W, and N (Test M without its noise)
TESTS = ("M", "W", "N")
#: seconds before the forgetting oracle starts, per plant (on the attractor of a chaotic one)
TRANSIENT = {"lorenz": 5.0, "rossler": 20.0}


# ------------------------------------------------------------------------------------------
# runs
# ------------------------------------------------------------------------------------------
class Run(NamedTuple):
    """A ``kkl-casadi run`` directory as the benchmarks read it."""

    dir: Path
    config: dict          # run.json ({} for a run that predates it)
    metrics: dict | None  # metrics.json (None while the run has not finished)
    system: Any           # the SymbolicSystem
    Q: np.ndarray
    R: np.ndarray
    seed: int | None
    preset: str | None


def read_metrics(run_dir) -> dict:
    """``metrics.json`` of a run directory."""
    return json.loads((Path(run_dir) / "metrics.json").read_text())


def load_run(run_dir, *, need_metrics: bool = False) -> Run:
    """Read a run directory: ``run.json`` (what was asked), ``metrics.json`` (what came out,
    if present), the plant, Q, R, seed and preset.

    Raises ``SystemExit`` with a message if the folder holds neither file, or no
    ``metrics.json`` with ``need_metrics``.
    """
    from kkl_casadi.systems import get_system
    d = Path(run_dir)
    cfg = json.loads((d / "run.json").read_text()) if (d / "run.json").is_file() else {}
    m = read_metrics(d) if (d / "metrics.json").is_file() else None
    if m is None and (need_metrics or not cfg):
        raise SystemExit(f"{d} holds no metrics.json: run `kkl-casadi run ... --out {d}` first")
    src = m if m is not None else {}
    spec = cfg.get("system") or src.get("system_spec") or src.get("system") \
        or cfg.get("system_name")
    Q = np.asarray(cfg.get("Q", src.get("Q")), float)
    R = np.asarray(cfg.get("R", src.get("R")), float)
    seed = cfg.get("seed", src.get("seed"))
    preset = cfg.get("preset", src.get("preset"))
    return Run(d, cfg, m, get_system(spec), Q, R, seed, preset)


def load_learned(run_dir, system=None, names: Iterable[str] = LEARNED, *,
                 missing_ok: bool = False) -> dict:
    """The learned observers ``{name: KKLObserver}`` of ``run_dir/stage2`` (``run_dir`` may
    also be a run's ``compare_R`` folder); with ``missing_ok`` those without a file are left
    out, and ``kkl_regress`` without one always (a run of a system with inputs, or made before
    runs fitted it, has none)."""
    from kkl_casadi.kkl import load_observer
    from kkl_casadi.kkl.checkpoint import observer_path
    from kkl_casadi.options import canonical_variant
    out = {}
    for name in names:
        p = observer_path(Path(run_dir) / "stage2", canonical_variant(name, learned=True))
        if (missing_ok or name == "kkl_regress") and not p.is_file():
            continue
        out[name] = load_observer(p, system)
    return out


def load_stage1(run_dir):
    """The stage-1 ``P̂⁻¹`` of ``run_dir/stage1`` (or of a run's ``compare_R`` folder)."""
    from kkl_casadi.riccati import load_info_inv
    return load_info_inv(Path(run_dir) / "stage1")


def baselines(system, info_inv, Q, R) -> dict:
    """The run's references with weights Q, R: ``pgain`` (on ``info_inv``) and the
    yardstick's filters ``ekf`` (sampled-data), ``ukf`` and ``ekf_ct`` (continuous-time)."""
    from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, PGain
    return {"pgain": PGain(system, info_inv, R), "ekf": EKF(system, Q, R),
            "ukf": UKF(system, Q, R), "ekf_ct": EKFContinuous(system, Q, R)}


def qube_alpha_rmse(system, observers: Mapping) -> dict:
    """``{recording: {observer: α RMSE}}`` on the eight Qube-Servo 2 recordings, each run by
    :func:`kkl_casadi.estimate` as a user would (modulo 2π, from the first time + 2 s; None
    where an estimate diverged)."""
    import kkl_casadi
    from kkl_casadi import datasets
    names = list(system.output_names)
    rows = {}
    for i in range(1, 9):
        d = datasets.qube_servo2_recording(i)
        est = kkl_casadi.estimate(observers, d["time"], np.stack([d[n] for n in names], -1),
                                  system=system, reference={"alpha": d["alpha"]})
        rows[i] = {n: est.scores["rmse"][n]["alpha"] for n in observers}
    return rows


def yardstick_of(block: Mapping, test: str = "M") -> str:
    """The yardstick of ``test`` in an evaluation block: the filter (``ekf``, ``ukf``,
    ``ekf_ct``) with the lowest RMSE, as the library defines it
    (:func:`kkl_casadi.evaluation.yardstick.yardstick_name`); ``ekf`` if none was run."""
    from kkl_casadi.evaluation.yardstick import yardstick_name
    return yardstick_name(block.get(test, {})) or "ekf"


def check_versions(runs: Mapping[str, Mapping]) -> int:
    """The one evaluation-protocol version of several runs' metrics (``{label: metrics}``);
    exits with the library's message when they differ."""
    from kkl_casadi.errors import ConfigError
    from kkl_casadi.evaluation.protocol import check_protocol_versions
    try:
        return check_protocol_versions(runs)
    except ConfigError as exc:
        raise SystemExit(str(exc)) from None


def stage1_info_inv(system, R, how: str):
    """A stage-1 ``P̂⁻¹`` for a stage-2 benchmark, by ``how``:

    * ``const``: the constant ARE solution at the origin (exact for a linear plant, a proxy
      for a nonlinear one; the linearization there must be detectable),
    * a preset name (``smoke``, ``quick``, ``paper``): trained here (Q = I, seed 0),
    * a directory pattern with ``{system}`` (e.g. ``runs/bench_{system}_quick``): the
      network of that run's ``stage1/`` or ``compare_R/stage1/``, whichever was trained
      with this R.
    """
    from kkl_casadi.riccati import ConstantInfoInv, load_info_inv, train_info_inv
    if "{system}" in how:
        run = Path(how.format(system=system.name))
        for sub in ("stage1", "compare_R/stage1"):
            if not (run / sub).is_dir():
                continue
            net = load_info_inv(run / sub)
            if np.allclose(np.asarray(net.meta["R"], float), np.atleast_2d(R)):
                return net
        raise FileNotFoundError(f"no stage-1 network with R={R} under {run}")
    if how == "const":
        from linear_check import solve_filter_are
        A0, C0 = system.linearize(np.zeros(system.nx))
        return ConstantInfoInv(solve_filter_are(A0, C0, np.eye(system.nx),
                                                np.atleast_2d(R)).S)
    net, _ = train_info_inv(system, 1.0, R, preset=how, seed=0, progress=False)
    return net


# ------------------------------------------------------------------------------------------
# ratios and table cells: the one divergence rule (module docstring)
# ------------------------------------------------------------------------------------------
def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def merged(*blocks: Mapping) -> dict:
    """One evaluation block ``{test: {observer: metrics}}`` from several evaluations of the
    same trajectories (e.g. the yardstick's and the observer's, evaluated apart)."""
    out: dict = {}
    for b in blocks:
        for test, obs in b.items():
            if isinstance(obs, Mapping):
                out.setdefault(test, {}).update(obs)
    return out


def best_over_yardstick(block: Mapping, test: str = "M", learned: Iterable[str] = LEARNED,
                        yardstick: str | None = None, pick: str | None = None) -> dict:
    """RMSE of the best of ``learned`` over the ``yardstick``'s, on ``test``.

    Parameters
    ----------
    block : the ``evaluation`` block of metrics.json (or ``EvaluationResult.block``):
        ``{test: {observer: {"rmse", "rmse_finite", "diverged", ...}}}``
    test : the test whose RMSEs are divided
    learned : the candidates (one name: that observer's ratio)
    yardstick : the observer divided by; default the test's yardstick (the
        lowest RMSE of ``ekf``, ``ukf``, ``ekf_ct``, :func:`yardstick_of`)
    pick : the test that picks the best candidate (lowest finite RMSE); default: the observer
        the run chose on its validation trajectories (``block["selection"]["chosen"]``) when
        it is among ``learned``, else ``test`` (a protocol-1 run chose none)

    Returns
    -------
    dict with ``test``, ``pick``, ``best`` (name or None), ``rmse`` (its RMSE on ``test``),
    ``yardstick``, ``yardstick_rmse``, ``yardstick_diverged``, ``ratio`` (None when the
    yardstick diverged on a trajectory or has no positive finite RMSE, or there is no best),
    ``ratio_finite`` (over the yardstick's RMSE on its non-diverged trajectories, None
    without one) and ``reason`` (why ``ratio`` is None; None otherwise).
    """
    learned = list(learned)
    chosen = (block.get("selection") or {}).get("chosen")
    if pick is None and chosen in learned and len(learned) > 1:
        pick = "validation"
    pick = test if pick is None else pick
    yardstick = yardstick_of(block, test) if yardstick is None else yardstick
    out = {"test": test, "pick": pick, "best": None, "rmse": None, "yardstick": yardstick,
           "yardstick_rmse": None, "yardstick_diverged": None, "ratio": None,
           "ratio_finite": None, "reason": None}
    if pick == "validation":
        best = chosen
    else:
        cand = {n: block[pick][n]["rmse"] for n in learned
                if n in block.get(pick, {}) and _finite(block[pick][n].get("rmse"))}
        if not cand:
            out["reason"] = f"no observer of {list(learned)} has a finite Test-{pick} RMSE"
            return out
        best = min(cand, key=cand.get)
    out["best"] = best
    if best not in block.get(test, {}) or yardstick not in block.get(test, {}):
        missing = best if best not in block.get(test, {}) else yardstick
        out["reason"] = f"Test {test} has no {missing}"
        return out
    num = block[test][best].get("rmse")
    y = block[test][yardstick]
    y_rmse, y_div = y.get("rmse"), int(y.get("diverged") or 0)
    out.update(rmse=num, yardstick_rmse=y_rmse, yardstick_diverged=y_div)
    if not _finite(num):
        num = math.inf   # the candidate diverged on this test: an infinite ratio, said so
    fin = y.get("rmse_finite", y_rmse if y_div == 0 else None)
    if _finite(fin) and fin > 0:
        out["ratio_finite"] = num / fin
    if y_div > 0:
        of = f" of {y['n_traj']}" if "n_traj" in y else ""
        out["reason"] = f"{yardstick} diverged on {y_div}{of} Test-{test} trajectories"
    elif not (_finite(y_rmse) and y_rmse > 0):
        out["reason"] = f"{yardstick} has no positive finite Test-{test} RMSE ({y_rmse})"
    else:
        out["ratio"] = num / y_rmse
    return out


def ratio_value(r: Mapping) -> float | None:
    """The number :func:`format_ratio` prints: ``ratio``, else ``ratio_finite``."""
    return r["ratio"] if r["ratio"] is not None else r["ratio_finite"]


def format_ratio(r: Mapping, nd: int = 3) -> str:
    """``ratio`` as ``0.123``; else ``ratio_finite`` marked ``0.123f2`` (the yardstick diverged
    on 2 trajectories; to its RMSE over the others); else ``—``."""
    if r["ratio"] is not None:
        return f"{r['ratio']:.{nd}f}"
    if r["ratio_finite"] is not None:
        return f"{r['ratio_finite']:.{nd}f}f{r['yardstick_diverged']}"
    return "—"


def rmse_cell(m: Mapping, nd: int = 4) -> str:
    """One observer's RMSE by the same rule: over all trajectories when none diverged, else
    over the non-diverged ones marked ``f<k>`` (``inf`` if every one diverged)."""
    k, r = int(m.get("diverged") or 0), m.get("rmse")
    if k == 0 and _finite(r):
        return f"{r:.{nd}f}"
    fin = m.get("rmse_finite")
    return f"{fin:.{nd}f}f{k}" if _finite(fin) else "inf"


def observer_rows(ev: Mapping, names: Iterable[str], width: int = 22) -> None:
    """Print Test-M / Test-W RMSE (:func:`rmse_cell`), settled and diverged counts of
    ``names`` in the evaluation block ``ev``."""
    print(f"{'observer':{width}s} {'Test M':>9s} {'Test W':>9s} {'settled M':>9s} "
          f"{'div M':>6s} {'div W':>6s}")
    for n in names:
        bm, bw = ev["M"][n], ev["W"].get(n, {})
        print(f"{n:{width}s} {rmse_cell(bm):>9s} {rmse_cell(bw) if bw else '—':>9s} "
              f"{bm.get('converged', 0):9d} {bm['diverged']:6d} {bw.get('diverged', 0):6d}")


def seed_stats(values: Iterable[float | None]) -> dict:
    """median, worst, spread (max − min) and n of the values that are not None."""
    v = [float(x) for x in values if x is not None]
    if not v:
        return {"median": None, "worst": None, "spread": None, "n": 0}
    return {"median": statistics.median(v), "worst": max(v), "spread": max(v) - min(v),
            "n": len(v)}


# ------------------------------------------------------------------------------------------
# timing and threads
# ------------------------------------------------------------------------------------------
class Timer:
    """What :func:`timed` yields: ``seconds`` is set when the block ends."""

    seconds: float = math.nan


@contextmanager
def timed() -> Iterator[Timer]:
    """``with timed() as t: work()`` then ``t.seconds`` (wall clock, ``time.perf_counter``)."""
    t = Timer()
    t0 = time.perf_counter()
    try:
        yield t
    finally:
        t.seconds = time.perf_counter() - t0


def best_time(fn: Callable[[], Any], repeat: int, warmup: int = 1) -> float:
    """Shortest wall time of ``repeat`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        with timed() as t:
            fn()
        times.append(t.seconds)
    return min(times)


def median_per_call(fn: Callable[[], Any], calls: int, repeat: int,
                    warmup: int | None = None) -> float:
    """Median over ``repeat`` blocks of ``calls`` calls of the time per call, after
    ``warmup`` (default ``calls // 10``, at least 1) untimed calls."""
    for _ in range(max(1, calls // 10) if warmup is None else warmup):
        fn()
    ts = []
    for _ in range(repeat):
        with timed() as t:
            for _ in range(calls):
                fn()
        ts.append(t.seconds / calls)
    return float(np.median(ts))


def pin_threads(n: int | None) -> int:
    """Run torch on ``n`` CPU threads (None: leave its default) and set ``OMP_NUM_THREADS`` /
    ``MKL_NUM_THREADS`` to ``n`` for the processes started from here; returns the count."""
    import torch
    if n is not None:
        if n < 1:
            raise SystemExit(f"--threads must be >= 1, got {n}")
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(n)
        torch.set_num_threads(n)
    return torch.get_num_threads()


# ------------------------------------------------------------------------------------------
# flags
# ------------------------------------------------------------------------------------------
def arguments(doc: str | None, *, seed: int | None = None, threads: int | None = None,
              json_out: bool = False) -> argparse.ArgumentParser:
    """The parser a benchmark starts from: its description is the first paragraph of ``doc``
    (the script's docstring); ``seed`` adds ``--seed`` with that default, ``threads`` adds
    ``--threads`` (torch CPU threads, see :func:`pin_threads`) with that default, ``json_out``
    adds ``--json PATH`` (also write the table there, :func:`write_json`)."""
    first = (doc or "").strip().split("\n\n")[0]
    ap = argparse.ArgumentParser(description=" ".join(first.split()),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    if seed is not None:
        ap.add_argument("--seed", type=int, default=seed, help="seed")
    if threads is not None:
        ap.add_argument("--threads", type=int, default=threads, help="torch CPU threads")
    if json_out:
        ap.add_argument("--json", type=Path, default=None, help="also write the table as JSON")
    return ap


def add_run_argument(ap: argparse.ArgumentParser, **kw) -> None:
    """``--run DIR``: a run directory of ``kkl-casadi run`` (``kw`` updates the argparse
    keywords: ``default``, ``required``, ``action="append"``, ``help``)."""
    opts = dict(type=Path, default=None, help="run directory of `kkl-casadi run`")
    opts.update(kw)
    ap.add_argument("--run", **opts)


def stage2_arguments(doc: str | None, parts: Iterable[str], run_help: str
                     ) -> argparse.ArgumentParser:
    """The flags every stage-2 benchmark shares: the part to run, ``--run``, ``--threads``,
    ``--preset`` (a stage-2 preset) and ``--stage1`` (where the P̂⁻¹ comes from,
    :func:`stage1_info_inv`)."""
    from kkl_casadi.options import STAGE2_PRESETS
    ap = arguments(doc, threads=1)
    ap.add_argument("part", choices=list(parts))
    add_run_argument(ap, help=run_help)
    ap.add_argument("--preset", default="quick", choices=sorted(STAGE2_PRESETS))
    ap.add_argument("--stage1", default="const",
                    help="const | smoke | quick | paper (train it), or a run directory pattern "
                         "such as 'runs/bench_{system}_quick' (reuse a pipeline run's P̂⁻¹)")
    return ap


def parse_stage2_arguments(ap: argparse.ArgumentParser, set_help: str) -> argparse.Namespace:
    """Add ``--set JSON`` (stage-2 options, as ``args.overrides``), parse, pin the threads."""
    import logging
    ap.add_argument("--set", default=None, metavar="JSON", help=set_help)
    args = ap.parse_args()
    args.overrides = json.loads(args.set) if args.set else {}
    pin_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    return args


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` (nothing when ``path`` is None)."""
    if path is not None:
        Path(path).write_text(json.dumps(obj, indent=1))
