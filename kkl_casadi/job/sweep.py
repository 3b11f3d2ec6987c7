"""A sweep over training seeds: one :func:`~.pipeline.run` per seed, then a summary.

``sweep(system, seeds=[0, 1, 2], jobs=2, ...)`` runs each seed in its own directory
``OUT/seed_<s>/`` — in this process (``jobs=1``), in ``jobs`` parallel processes on this machine
(``backend="process"``), or as tasks of an existing Ray cluster (``backend="ray"``, the optional
``ray`` extra) — and writes into ``OUT``:

``summary.json``
    per seed: Test-M / Test-W RMSE of every observer, the best learned KKL and its ratio to the
    EKF, divergences; over seeds: median, worst, best and spread (max − min) of the ratios.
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

from ..options import VARIANTS
from ..errors import ConfigError
from ..seeding import check_seed
from ..storage import atomic_write_json, atomic_write_text
from .parallel import guard_worker, stop_workers

log = logging.getLogger(__name__)

__all__ = ["BACKENDS", "summarize", "sweep"]

#: how the per-seed runs are executed
BACKENDS = ("process", "ray")
#: observers whose Test-M RMSE competes for "best learned KKL"
LEARNED = tuple(VARIANTS)


def _run_one(spec: str, seed: int, kwargs: dict, threads: int,
             log_level: int = logging.INFO) -> dict:
    """One seed's run (in a worker process or a Ray task): its metrics.json content."""
    import torch

    from .pipeline import run

    logging.basicConfig(level=log_level,
                        format=f"%(asctime)s seed {seed} %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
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
    cpus = max(1, int(ray.available_resources().get("CPU", 1)) // jobs)
    task = ray.remote(num_cpus=cpus)(_run_one)
    args = dict(kw, progress=False)
    refs = {s: task.remote(spec, s, dict(args, out=str(dirs[s].resolve())), cpus)
            for s in seeds}
    return {s: ray.get(r) for s, r in refs.items()}


# ---------------------------------------------------------------------------------------------
# summary
# ---------------------------------------------------------------------------------------------
def _stats(values: Sequence[float]) -> dict:
    v = np.asarray([x for x in values if x is not None], float)
    if v.size == 0:
        return {"median": None, "worst": None, "best": None, "spread": None, "n": 0}
    fin = v[np.isfinite(v)]
    return {"median": float(np.median(v)), "worst": float(np.max(v)),
            "best": float(np.min(v)),
            "spread": float(fin.max() - fin.min()) if fin.size else None, "n": int(v.size)}


def _seed_row(m: dict) -> dict:
    ev = m["evaluation"]
    row: dict[str, Any] = {"seed": m.get("seed")}
    for test in [t for t in ("M", "W", "N") if t in ev]:
        block = ev.get(test, {})
        rmse = {k: block[k]["rmse"] for k in block if isinstance(block[k], dict)
                and "rmse" in block[k]}
        learned = {k: v for k, v in rmse.items() if k in LEARNED and v is not None
                   and math.isfinite(v)}
        best = min(learned, key=learned.get) if learned else None
        ekf = rmse.get("ekf")
        row[test] = {
            "rmse": rmse,
            "best_kkl": best,
            "best_over_ekf": (learned[best] / ekf) if (best and ekf) else None,
            "opt_latent_over_ekf": (rmse["kkl_opt_latent"] / ekf)
            if (ekf and rmse.get("kkl_opt_latent") is not None) else None,
            "diverged": {k: int(block[k].get("diverged", 0)) for k in block
                         if isinstance(block[k], dict) and "diverged" in block[k]},
        }
    mm = row["M"]["rmse"]
    if "N" in row:
        # the noise-free error of the observer one would publish: the Test-M best
        nn, pick = row["N"]["rmse"], row["M"]["best_kkl"]
        row["N"]["m_best_over_ekf"] = (nn[pick] / nn["ekf"]) if (
            pick in nn and nn.get("ekf")) else None
    row["opt_latent_below_contract"] = (
        bool(mm["kkl_opt_latent"] < mm["kkl_contract"])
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
    ratio = low / high if high else None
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
        of every observer, ``best_kkl``, ``best_over_ekf``, ``opt_latent_over_ekf``,
        divergences, ``opt_latent_below_contract``, ``weight_claim`` (§6.3 for
        ``kkl_opt_latent``: Test-W RMSE trained with the lower R over the higher R, and
        whether it is below 1)); ``over_seeds`` with ``median``, ``worst``, ``best``,
        ``spread`` (max − min) of ``M_best_over_ekf``, ``W_best_over_ekf``,
        ``N_best_over_ekf`` (Test N, no noise), ``N_m_best_over_ekf`` (Test N ratio of the
        observer that is best on Test M) and ``M_opt_latent_over_ekf``,
        ``learned_diverged`` (total), ``opt_latent_below_contract`` and
        ``weight_claim_holds`` (counts of seeds); ``covers`` says what the statistics are
        over.
    """
    if not results:
        raise ConfigError("nothing to summarize: no seed finished")
    first = next(iter(results.values()))
    rows = [_seed_row(results[s]) for s in sorted(results)]
    for r in rows:
        if dirs is not None:
            r["dir"] = str(dirs[r["seed"]])
    over = {
        "M_best_over_ekf": _stats([r["M"]["best_over_ekf"] for r in rows]),
        "W_best_over_ekf": _stats([r["W"]["best_over_ekf"] for r in rows]),
        "M_opt_latent_over_ekf": _stats([r["M"]["opt_latent_over_ekf"] for r in rows]),
        "N_best_over_ekf": _stats([r["N"]["best_over_ekf"] for r in rows if "N" in r]),
        "N_m_best_over_ekf": _stats([r["N"]["m_best_over_ekf"] for r in rows if "N" in r]),
        "weight_claim_holds": int(sum(bool(r["weight_claim"] and r["weight_claim"]["holds"])
                                      for r in rows)),
        "learned_diverged": int(sum(r["learned_diverged"] for r in rows)),
        "opt_latent_below_contract": int(sum(bool(r["opt_latent_below_contract"])
                                             for r in rows)),
    }
    n_traj = first["evaluation"].get("protocol", {}).get("n_traj")
    return {"system": first.get("system"), "preset": first.get("preset"),
            "seeds": [r["seed"] for r in rows], "per_seed": rows, "over_seeds": over,
            "covers": (f"statistics over {len(rows)} training seeds; each seed's RMSE is over "
                       f"its {n_traj} Test-M / Test-W trajectories (protocol seeds fixed)")}


def _f(v, nd=3) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def report(summary: dict) -> str:
    """``report.md`` of a sweep."""
    o = summary["over_seeds"]
    lines = [f"# Sweep: {summary['system']}, preset {summary['preset']}, "
             f"seeds {summary['seeds']}", "",
             f"{summary['covers']}. Ratios are best learned KKL (lowest RMSE of "
             f"{', '.join(LEARNED)}) over the EKF with the same Q, R; below 1 the learned "
             "observer is better.", "",
             "| seed | best KKL (M) | best / EKF, Test M | kkl_opt_latent / EKF, M | "
             "best / EKF, Test W | Test N (no noise): M-best / EKF | learned diverged | "
             "opt_latent < contract | §6.3: W(low R) / W(high R) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in summary["per_seed"]:
        claim = r.get("weight_claim") or {}
        lines.append(f"| {r['seed']} | {r['M']['best_kkl']} | {_f(r['M']['best_over_ekf'])} | "
                     f"{_f(r['M']['opt_latent_over_ekf'])} | {_f(r['W']['best_over_ekf'])} | "
                     f"{_f(r.get('N', {}).get('m_best_over_ekf'))} | "
                     f"{r['learned_diverged']} | {r['opt_latent_below_contract']} | "
                     f"{_f(claim.get('W_low_over_high'))} |")
    lines += ["", "| over seeds | median | worst | best | spread (max − min) |",
              "|---|---|---|---|---|"]
    for key, label in (("M_best_over_ekf", "best / EKF, Test M"),
                       ("M_opt_latent_over_ekf", "kkl_opt_latent / EKF, Test M"),
                       ("W_best_over_ekf", "best / EKF, Test W"),
                       ("N_m_best_over_ekf", "Test-M best KKL / EKF, Test N (no noise)"),
                       ("N_best_over_ekf", "best / EKF, Test N (no noise)")):
        s = o.get(key)
        if not s or not s["n"]:
            continue
        lines.append(f"| {label} | {_f(s['median'])} | {_f(s['worst'])} | {_f(s['best'])} | "
                     f"{_f(s['spread'])} |")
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
    ax.set_ylabel("best learned KKL RMSE / EKF RMSE")
    ax.set_title(f"{summary['system']} ({summary['preset']} preset)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=8)
    save_figure(fig, path)
    plt.close(fig)
    return path.name
