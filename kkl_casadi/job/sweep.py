"""A sweep over training seeds: one :func:`~.pipeline.run` per seed, then a summary.

``sweep(system, seeds=[0, 1, 2], jobs=2, ...)`` runs each seed in its own directory
``OUT/seed_<s>/`` — in this process (``jobs=1``), in ``jobs`` parallel processes on this machine
(``backend="process"``), or as tasks of an existing Ray cluster (``backend="ray"``, the optional
``ray`` extra) — and writes into ``OUT``:

``summary.json``
    per seed: Test-M / Test-W RMSE of every observer, the best learned KKL and its ratio to the
    EKF, divergences; over seeds: median, worst, best and spread (max − min) of the ratios.
    The ratios follow the one divergence rule of the benchmarks (``benchmarks/common.py``,
    ``best_over_yardstick``): over all trajectories; None, with the reason beside it
    (``*_reason``), if the EKF diverged on any trajectory or has no finite RMSE — never a
    division by inf — and beside it ``*_finite``, over the EKF's RMSE on its non-diverged
    trajectories.  The statistics over seeds leave the None ones out and say which
    (``left_out``, ``left_out_seeds``).
``report.md``
    the same as tables, with what they cover (seeds; each RMSE is over the run's trajectories).
``sweep_ratios.png``
    best-KKL / EKF Test-M and Test-W RMSE per seed.

Every seed's run is resumable like any run; rerunning the sweep resumes each of them.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..evaluation.protocol import check_protocol_versions, protocol_version
from ..evaluation.yardstick import LEARNED as YARDSTICK_LEARNED
from ..evaluation.yardstick import yardstick_name
from ..seeding import check_seed
from ..storage import atomic_write_json, atomic_write_text
from .parallel import guard_worker, stop_workers

log = logging.getLogger(__name__)

__all__ = ["BACKENDS", "summarize", "sweep"]

#: how the per-seed runs are executed
BACKENDS = ("process", "ray")
#: observers that compete for "best learned" (chosen on validation trajectories by the run)
LEARNED = YARDSTICK_LEARNED


def _run_one(spec: str, seed: int, kwargs: dict, threads: int,
             log_level: int = logging.INFO) -> dict:
    """One seed's run (in a worker process or a Ray task): its metrics.json content."""
    import torch

    from .pipeline import run

    # force: a worker process (of the pool or of Ray) runs several seeds one after the other,
    # and each one's records carry its own seed and the level of the process that sent it
    logging.basicConfig(level=log_level,
                        format=f"%(asctime)s seed {seed} %(name)s: %(message)s",
                        datefmt="%H:%M:%S", force=True)
    if threads:
        torch.set_num_threads(threads)
    return run(spec, seed=seed, **kwargs)


def _check(seeds, jobs, backend, system) -> list[int]:
    seeds = [check_seed(s) for s in seeds]
    if not seeds:
        raise ConfigError("give at least one seed (--seeds 0 1 2)")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds must be distinct, got {seeds}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if (jobs > 1 or backend == "ray") and not isinstance(system, str):
        raise ConfigError("parallel sweeps need the system as a name or 'module:function' "
                          "string (each worker builds it itself), not a SymbolicSystem object")
    return seeds


def sweep(system: Any, seeds: Sequence[int], *, jobs: int = 1, backend: str = "process",
          out=None, preset: str = "quick", R: Any = None, Q: Any = None, device: str = "cpu",
          progress: bool = True, compare_R: bool = True, run_jobs: int = 1) -> dict:
    """Run the pipeline once per training seed and summarize over seeds.

    Parameters
    ----------
    system : str or SymbolicSystem
        Catalogue name or ``package.module:function`` (a string is required when
        ``jobs > 1`` or ``backend="ray"``).
    seeds : sequence of int
        Distinct non-negative training seeds; seed ``s`` runs in ``out/seed_<s>``.
    jobs : int
        Parallel runs (``backend="process"``: worker processes on this machine, each with
        ``cores // jobs`` torch threads for its evaluation; ``"ray"``: concurrent Ray tasks).
        The numbers do not depend on it (:data:`~.pipeline.TRAIN_THREADS`).
    backend : {"process", "ray"}
        ``"ray"`` connects to the cluster given by ``RAY_ADDRESS`` (or starts a local one);
        it needs ``pip install "kkl-casadi[ray]"``.
    out : path-like, default ``runs/<system>_<preset>_sweep``
    preset, R, Q, device, compare_R
        As :func:`~.pipeline.run`.
    progress : bool
        Progress bars (only for ``jobs=1``; parallel runs log instead).
    run_jobs : int
        With ``jobs=1`` (one seed after the other, in this process): worker processes for the
        trainings of each run (``pipeline.run(jobs=...)``; the command line passes
        :func:`~.parallel.default_jobs`).  Needs the system as a string when above 1.

    Returns
    -------
    dict
        The content of ``summary.json`` (see :func:`summarize`).
    """
    seeds = _check(seeds, jobs, backend, system)
    name = system if isinstance(system, str) else system.name
    out = Path(out) if out is not None else \
        Path("runs") / f"{str(name).replace(':', '_')}_{preset}_sweep"
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is a file; give a directory")
    kw = dict(preset=preset, R=R, Q=Q, device=device, compare_R=compare_R)
    dirs = {s: out / f"seed_{s}" for s in seeds}
    log.info("sweep of %s, preset %s, over seeds %s (%d at a time, %s backend), into %s",
             name, preset, ", ".join(map(str, seeds)), jobs, backend, out)
    if backend == "ray":
        results = _sweep_ray(system, seeds, dirs, kw, jobs)
    elif jobs == 1:  # one seed after the other, each with its trainings on run_jobs workers
        from .pipeline import run
        inner = run_jobs if isinstance(system, str) else 1
        results = {s: run(system, seed=s, out=dirs[s], progress=progress, jobs=inner, **kw)
                   for s in seeds}
    else:
        results = _sweep_processes(system, seeds, dirs, kw, jobs)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize({s: results[s] for s in seeds}, dirs=dirs)
    summary["figure"] = _plot(summary, out / "sweep_ratios.png")
    atomic_write_json(out / "summary.json", summary)
    atomic_write_text(out / "report.md", report(summary))
    return summary


def _sweep_processes(spec, seeds, dirs, kw, jobs) -> dict:
    import concurrent.futures as cf
    import multiprocessing as mp

    threads = max(1, (os.cpu_count() or 1) // jobs)
    args = dict(kw, progress=False)
    level = logging.getLogger().getEffectiveLevel()
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"),
                                initializer=guard_worker, initargs=(os.getpid(),)) as ex:
        try:
            futs = {ex.submit(_run_one, spec, s, dict(args, out=str(dirs[s])), threads, level):
                    s for s in seeds}
            results = {}
            for f in cf.as_completed(futs):
                s = futs[f]
                results[s] = f.result()
                log.info("sweep: seed %d done (%d of %d seeds), its run in %s", s,
                         len(results), len(seeds), dirs[s])
        except BaseException:  # a failed seed, Ctrl-C or SIGTERM: stop the others now
            stop_workers(ex)
            raise
        return results


def _sweep_ray(spec, seeds, dirs, kw, jobs) -> dict:
    try:
        import ray
    except ImportError as exc:
        raise ConfigError("backend='ray' needs Ray: pip install \"kkl-casadi[ray]\"") from exc
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"))
    # CPUs (and torch threads) per task: the cluster's over jobs, as the process backend's
    # cores // jobs, but never more than one node has (a task needing more would never start)
    nodes = [n.get("Resources", {}).get("CPU", 0) for n in ray.nodes() if n.get("Alive")]
    total = int(ray.cluster_resources().get("CPU", 1))
    cpus = max(1, min(total // jobs, int(max(nodes, default=1))))
    task = ray.remote(num_cpus=cpus)(_run_one)
    args = dict(kw, progress=False)
    level = logging.getLogger().getEffectiveLevel()  # the workers log as the process ones do
    refs = {task.remote(spec, s, dict(args, out=str(dirs[s].resolve())), cpus, level): s
            for s in seeds}
    results, pending = {}, list(refs)
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            s = refs[done[0]]
            results[s] = ray.get(done[0])
            log.info("sweep: seed %d done (%d of %d seeds), its run in %s", s, len(results),
                     len(seeds), dirs[s])
    except BaseException as exc:  # a failed seed, Ctrl-C or SIGTERM: stop the others now
        for r in pending:
            ray.cancel(r, force=True)
        cause = getattr(exc, "cause", None)
        if isinstance(exc, ray.exceptions.RayTaskError) and isinstance(cause, Exception):
            # the seed's own error, as the process backend raises it (a KKLError stays a
            # one-line message); the task's traceback is chained below it
            raise cause from exc
        raise
    return results


# ---------------------------------------------------------------------------------------------
# summary
# ---------------------------------------------------------------------------------------------
def _stats(values: Sequence[float], seeds: Sequence[int] | None = None,
           reasons: Sequence[str | None] | None = None) -> dict:
    """median, worst, best, spread (max − min of the finite ones) and n of the values that are
    not None; ``left_out`` counts the None ones and ``left_out_seeds`` gives each one's seed and
    reason, ``[{"seed", "reason"}]`` (when ``seeds`` / ``reasons`` are given)."""
    values = list(values)
    seeds = list(seeds) if seeds is not None else list(range(len(values)))
    reasons = list(reasons) if reasons is not None else [None] * len(values)
    left = [{"seed": s, "reason": r or "no ratio"}
            for s, x, r in zip(seeds, values, reasons) if x is None]
    v = np.asarray([x for x in values if x is not None], float)
    out = {"median": None, "worst": None, "best": None, "spread": None, "n": 0}
    if v.size:
        fin = v[np.isfinite(v)]
        out = {"median": float(np.median(v)), "worst": float(np.max(v)),
               "best": float(np.min(v)),
               "spread": float(fin.max() - fin.min()) if fin.size else None, "n": int(v.size)}
    out.update(left_out=len(left), left_out_seeds=left)
    return out


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _over_ekf(test: str, block: dict, name: str | None, n_traj: int | None = None,
              yardstick: str = "ekf") -> tuple[float | None, float | None, str | None]:
    """``name``'s Test-``test`` RMSE over the ``yardstick``'s, by the one divergence rule of
    ``benchmarks/common.py`` (``best_over_yardstick``): ``(ratio, ratio_finite, reason)``.

    ``ratio`` is over all trajectories; it is None — never a division by inf — if the yardstick
    diverged on any trajectory or has no positive finite RMSE (``reason`` says which), and
    ``inf`` if ``name`` has no finite RMSE (it diverged; ``reason`` says so, as summary.json
    writes inf as null).  ``ratio_finite`` divides by the yardstick's RMSE over its
    non-diverged trajectories (``rmse_finite``; its ``rmse`` when it diverged nowhere), None
    without one.
    """
    if name is None:
        return None, None, (f"no learned observer ({', '.join(LEARNED)}) has a finite "
                            f"Test-{test} RMSE")
    for n in (name, yardstick):
        if not isinstance(block.get(n), dict):
            return None, None, f"Test {test} has no {n}"
    num = block[name].get("rmse")
    y = block[yardstick]
    y_rmse, y_div = y.get("rmse"), int(y.get("diverged") or 0)
    reason = None
    if not _finite(num):
        num = math.inf  # the observer diverged on this test: an infinite ratio, said so
        reason = f"{name} has no finite Test-{test} RMSE ({block[name].get('rmse')})"
    who = f"the yardstick ({yardstick})"
    fin = y.get("rmse_finite", y_rmse if y_div == 0 else None)
    ratio_finite = num / fin if (_finite(fin) and fin > 0) else None
    if y_div > 0:
        n = y.get("n_traj", n_traj)
        of = f" of {n}" if n is not None else ""
        return None, ratio_finite, f"{who} diverged on {y_div}{of} Test-{test} trajectories"
    if not (_finite(y_rmse) and y_rmse > 0):
        return None, ratio_finite, f"{who} has no positive finite Test-{test} RMSE ({y_rmse})"
    return num / y_rmse, ratio_finite, reason


def _rmse_or_inf(v) -> float:
    return float(v) if _finite(v) else math.inf


def _put(d: dict, key: str, r: tuple) -> None:
    """``key`` (the ratio), ``key_finite`` and ``key_reason`` into ``d``."""
    d[key], d[f"{key}_finite"], d[f"{key}_reason"] = r


def _yardstick_of(ev: dict, test: str) -> str:
    """The yardstick filter of a run's test (recorded by the run; ``ekf`` for a protocol-1
    run, which had no other filter)."""
    rec = (ev.get("yardstick") or {}).get(test) or {}
    return rec.get("observer") or yardstick_name(ev.get(test, {})) or "ekf"


def _seed_row(m: dict) -> dict:
    ev = m["evaluation"]
    n_traj = (ev.get("protocol") or {}).get("n_traj")
    row: dict[str, Any] = {"seed": m.get("seed"), "protocol_version": protocol_version(m)}
    chosen = (ev.get("selection") or {}).get("chosen")
    row["best_rule"] = ("chosen on validation trajectories" if chosen else
                        "lowest RMSE per test (the run chose none on validation)")
    for test in [t for t in ("M", "W", "N") if t in ev]:
        block = ev.get(test, {})
        rmse = {k: block[k]["rmse"] for k in block if isinstance(block[k], dict)
                and "rmse" in block[k]}
        learned = {k: v for k, v in rmse.items() if k in LEARNED and _finite(v)}
        best = chosen if chosen else (min(learned, key=learned.get) if learned else None)
        ys = _yardstick_of(ev, test)
        row[test] = {"rmse": rmse, "best_kkl": best, "yardstick": ys}
        _put(row[test], "best_over_ekf", _over_ekf(test, block, best, n_traj, ys))
        both = (((ev.get("yardstick") or {}).get(test) or {}).get("ratios") or {}).get(best)
        row[test]["best_over_ekf_both"] = None if both is None else both.get("ratio_both")
        row[test]["n_both"] = None if both is None else both.get("n_both")
        if "kkl_opt_latent" in block:
            _put(row[test], "opt_latent_over_ekf",
                 _over_ekf(test, block, "kkl_opt_latent", n_traj, ys))
        else:
            _put(row[test], "opt_latent_over_ekf", (None, None, f"Test {test} has no "
                                                    "kkl_opt_latent"))
        row[test]["diverged"] = {k: int(block[k].get("diverged", 0)) for k in block
                                 if isinstance(block[k], dict) and "diverged" in block[k]}
    mm = row["M"]["rmse"]
    if "N" in row:
        # the noise-free error of the observer one would publish: the Test-M best
        pick = row["M"]["best_kkl"]
        r = _over_ekf("N", ev["N"], pick, n_traj, row["N"]["yardstick"])
        if pick is not None and pick not in ev["N"]:
            r = (None, None, f"Test N has no {pick} (the Test-M best)")
        _put(row["N"], "m_best_over_ekf", r)
    row["opt_latent_below_contract"] = (  # a diverged one (inf; null on disk) is not below
        bool(_rmse_or_inf(mm["kkl_opt_latent"]) < _rmse_or_inf(mm["kkl_contract"]))
        if {"kkl_opt_latent", "kkl_contract"} <= mm.keys() else None)
    row["learned_diverged"] = sum(v for t in ("M", "W") for k, v in row[t]["diverged"].items()
                                  if k in LEARNED)
    row["weight_claim"] = _weight_claim(m)
    return row


def _weight_claim(m: dict) -> dict | None:
    """§6.3 for ``kkl_opt_latent``: Test-W RMSE of the observer trained with the lower R over
    the one trained with the higher R (below 1: the claim holds), or None without the
    comparison."""
    w = m["evaluation"].get("W", {})
    hit = [k for k in w if k.startswith("kkl_opt_latent_R")]
    if not hit or "kkl_opt_latent" not in w:
        return None
    try:
        r_other = float(hit[0][len("kkl_opt_latent_R"):])
        r_main = float(np.asarray(m["R"], float).reshape(-1)[0])
    except ValueError:  # a non-scalar comparison weight: no order to compare
        return None
    main, other = w["kkl_opt_latent"]["rmse"], w[hit[0]]["rmse"]
    low, high = (other, main) if r_other < r_main else (main, other)
    finite = all(v is not None and math.isfinite(v) for v in (low, high))
    ratio = low / high if finite and high > 0 else None  # inf is stored as null
    return {"observer": "kkl_opt_latent", "R_low": min(r_other, r_main),
            "R_high": max(r_other, r_main), "W_low_over_high": ratio,
            "holds": bool(ratio is not None and ratio < 1.0)}


def summarize(results: dict[int, dict], dirs: dict | None = None) -> dict:
    """The sweep summary from each seed's metrics.

    Parameters
    ----------
    results : {seed: metrics dict of that seed's run}
    dirs : {seed: run directory}, optional

    Returns
    -------
    dict
        ``system``, ``preset``, ``seeds``; ``per_seed`` (one row per seed: Test-M / Test-W RMSE
        of every observer, ``best_kkl``, ``best_over_ekf``, ``opt_latent_over_ekf`` (each
        None if the EKF diverged on a trajectory of the test or has no positive finite RMSE,
        with ``<key>_reason`` saying why — also when it is inf, the observer having diverged;
        None otherwise — and ``<key>_finite`` the ratio over the EKF's RMSE on its
        non-diverged trajectories), divergences, ``opt_latent_below_contract``,
        ``weight_claim`` (§6.3 for ``kkl_opt_latent``: Test-W RMSE trained with the lower R
        over the higher R, and whether it is below 1)); ``over_seeds`` with ``median``,
        ``worst``, ``best``, ``spread`` (max − min) of ``M_best_over_ekf``, ``W_best_over_ekf``,
        ``N_best_over_ekf`` (Test N, no noise), ``N_m_best_over_ekf`` (Test N ratio of the
        observer that is best on Test M) and ``M_opt_latent_over_ekf`` (each over the seeds
        whose ratio is not None; ``left_out`` counts the others and ``left_out_seeds`` lists
        ``{"seed", "reason"}``; the same over the ``_finite`` ratios as ``<key>_finite``),
        ``learned_diverged`` (total), ``opt_latent_below_contract`` and
        ``weight_claim_holds`` (counts of seeds); ``covers`` says what the statistics are
        over.
    """
    if not results:
        raise ConfigError("nothing to summarize: no seed finished")
    first = next(iter(results.values()))
    version = check_protocol_versions({f"seed {s}": results[s] for s in results},
                                      what="seeds")
    rows = [_seed_row(results[s]) for s in sorted(results)]
    for r in rows:
        if dirs is not None:
            r["dir"] = str(dirs[r["seed"]])

    def stats(test: str, key: str, suffix: str = "") -> dict:
        have = [r for r in rows if test in r]
        return _stats([r[test].get(key + suffix) for r in have], [r["seed"] for r in have],
                      [r[test].get(f"{key}_reason") for r in have])

    over = {
        "M_best_over_ekf": stats("M", "best_over_ekf"),
        "W_best_over_ekf": stats("W", "best_over_ekf"),
        "M_opt_latent_over_ekf": stats("M", "opt_latent_over_ekf"),
        "N_best_over_ekf": stats("N", "best_over_ekf"),
        "N_m_best_over_ekf": stats("N", "m_best_over_ekf"),
        "weight_claim_holds": int(sum(bool(r["weight_claim"] and r["weight_claim"]["holds"])
                                      for r in rows)),
        "learned_diverged": int(sum(r["learned_diverged"] for r in rows)),
        "opt_latent_below_contract": int(sum(bool(r["opt_latent_below_contract"])
                                             for r in rows)),
    }
    # beside each: the same ratios over the EKF's RMSE on its non-diverged trajectories
    for key in ("M_best_over_ekf", "W_best_over_ekf", "M_opt_latent_over_ekf",
                "N_best_over_ekf", "N_m_best_over_ekf"):
        test, name = key.split("_", 1)
        over[f"{key}_finite"] = stats(test, name, "_finite")
    n_traj = first["evaluation"].get("protocol", {}).get("n_traj")
    yardsticks = sorted({r[t]["yardstick"] for r in rows for t in ("M", "W", "N") if t in r})
    return {"system": first.get("system"), "preset": first.get("preset"),
            "protocol_version": version, "yardstick_filters": yardsticks,
            "seeds": [r["seed"] for r in rows], "per_seed": rows, "over_seeds": over,
            "covers": (f"statistics over {len(rows)} training seeds; each seed's RMSE is over "
                       f"its {n_traj} Test-M / Test-W trajectories (protocol seeds fixed)")}


def _f(v, nd=3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def _ratio_cell(row: dict, key: str, nd: int = 3) -> str:
    """A ratio of a per-seed row by the one divergence rule: ``key`` over all trajectories;
    else ``key_finite`` (over the EKF's non-diverged trajectories) marked ``f<k>``, k the EKF's
    diverged trajectories; else ``—``."""
    v = row.get(key)
    if v is not None:
        return _f(v, nd)
    fin = row.get(f"{key}_finite")
    if fin is None:
        return "—"
    ys = row.get("yardstick", "ekf")
    return f"{_f(fin, nd)}f{int((row.get('diverged') or {}).get(ys, 0))}"


def _n_rmse(row: dict) -> str:
    """The best learned observer's own Test-N RMSE (no noise: its bias), beside the
    yardstick's: without noise the yardstick's error is the integrators' alone, so a ratio
    to it says little."""
    n = row.get("N")
    if not n:
        return "—"
    best = row["M"]["best_kkl"]
    v, y = n["rmse"].get(best), n["rmse"].get(n.get("yardstick", "ekf"))
    return f"{_f(v, 4)} (yardstick {_f(y, 4)})" if v is not None else "—"


def report(summary: dict) -> str:
    """``report.md`` of a sweep."""
    o = summary["over_seeds"]
    lines = [f"# Sweep: {summary['system']}, preset {summary['preset']}, "
             f"seeds {summary['seeds']}", "",
             f"{summary['covers']}. Ratios are the best learned observer (of "
             f"{', '.join(LEARNED)}, chosen on each run's validation trajectories) over the "
             "yardstick: the lowest RMSE of the filters with the same Q, R and S₀ (the "
             "sampled-data EKF `ekf`, the UKF `ukf`, the continuous-time EKF `ekf_ct`), named "
             "per seed and test; below 1 the learned observer is better. Protocol version "
             f"{summary.get('protocol_version', 1)}.", "",
             "| seed | best learned | yardstick M / W / N | best / yardstick, Test M | "
             "kkl_opt_latent / yardstick, M | best / yardstick, Test W | best's Test-N RMSE "
             "(no noise) | "
             "learned diverged | opt_latent < contract | §6.3: W(low R) / W(high R) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary["per_seed"]:
        claim = r.get("weight_claim") or {}
        yards = " / ".join(str(r[t].get("yardstick", "ekf")) for t in ("M", "W", "N") if t in r)
        lines.append(f"| {r['seed']} | {r['M']['best_kkl']} | {yards} | "
                     f"{_ratio_cell(r['M'], 'best_over_ekf')} | "
                     f"{_ratio_cell(r['M'], 'opt_latent_over_ekf')} | "
                     f"{_ratio_cell(r['W'], 'best_over_ekf')} | "
                     f"{_n_rmse(r)} | "
                     f"{r['learned_diverged']} | {r['opt_latent_below_contract']} | "
                     f"{_f(claim.get('W_low_over_high'))} |")
    lines += ["", "| over seeds | median | worst | best | spread (max − min) | "
              "seeds left out |", "|---|---|---|---|---|---|"]
    left: list[str] = []
    for key, label in (("M_best_over_ekf", "best / yardstick, Test M"),
                       ("M_opt_latent_over_ekf", "kkl_opt_latent / yardstick, Test M"),
                       ("W_best_over_ekf", "best / yardstick, Test W")):
        s = o.get(key)
        if not s or not (s["n"] or s.get("left_out")):
            continue
        out = s.get("left_out", 0)
        lines.append(f"| {label} | {_f(s['median'])} | {_f(s['worst'])} | {_f(s['best'])} | "
                     f"{_f(s['spread'])} | {out} |")
        left += [f"{label}: seed {q['seed']} left out ({q['reason']})"
                 for q in s.get("left_out_seeds") or []]
    if left:
        lines += ["", "A ratio to a yardstick that diverged on a trajectory or has no finite "
                  "RMSE (or with no learned observer of finite RMSE) is not a number: its seed "
                  "is left out of the statistics above; the per-seed table gives, marked "
                  "`f<k>`, the ratio over the yardstick's RMSE on its trajectories that did "
                  "not diverge (k: those that did).", ""]
        lines += [f"- {x}" for x in left]
    lines += ["", f"Learned observers diverged on {o['learned_diverged']} trajectories in "
              f"total; kkl_opt_latent beat kkl_contract on Test M for "
              f"{o['opt_latent_below_contract']} of {len(summary['seeds'])} seeds; the "
              f"§6.3 claim (kkl_opt_latent trained with the lower R tracks Test W more "
              f"closely) held for {o.get('weight_claim_holds', 0)} of "
              f"{len(summary['seeds'])} seeds.", "",
              "Each seed's own `report.md` and `metrics.json` are in its `seed_<s>/` "
              "directory; `summary.json` holds these numbers; `sweep_ratios.png` draws them."]
    if summary.get("preset") == "smoke":
        lines.insert(0, "> **Smoke preset: the models are untrained (a plumbing check); the "
                        "numbers mean nothing.**\n")
    return "\n".join(lines) + "\n"


def _plot(summary: dict, path: Path) -> str:
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from ..evaluation.figures import save_figure

    rows = summary["per_seed"]
    seeds = [str(r["seed"]) for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(6.4, 3.6), constrained_layout=True)
    w = 0.38
    styles = (("M", "#0072B2", None, "--"), ("W", "#E69F00", "//", ":"))
    for k, (test, colour, hatch, dash) in enumerate(styles):
        vals = [r[test]["best_over_ekf"] if r[test]["best_over_ekf"] is not None else np.nan
                for r in rows]
        ax.bar(x + (k - 0.5) * w, vals, w, color=colour, hatch=hatch, edgecolor="black",
               linewidth=0.6, label=f"Test {test}")
        med = summary["over_seeds"][f"{test}_best_over_ekf"]["median"]
        if med is not None:
            ax.axhline(med, color=colour, linestyle=dash, linewidth=1.4,
                       label=f"median, Test {test}: {med:.3f}")
    ax.axhline(1.0, color="black", linewidth=0.8)
    ax.set_xticks(x, seeds)
    ax.set_xlabel("training seed")
    ax.set_ylabel("best learned RMSE / yardstick RMSE")
    ax.set_title(f"{summary['system']} ({summary['preset']} preset)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=8)
    save_figure(fig, path)
    plt.close(fig)
    return path.name
