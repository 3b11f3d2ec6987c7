"""Trust across training seeds: the per-seed tables of VdP and reverse Duffing, with targets.

Runs ``kkl_casadi.job.sweep.sweep`` for each system (one run per seed under
``ROOT/<system>/seed_<s>/``; existing runs resume, finished ones are only re-evaluated) and
prints, per system, one row per seed:

* the best learned observer (chosen by each run on its validation trajectories) over the
  yardstick (the lowest RMSE of ``ekf``, ``ukf``, ``ekf_ct``, named per row) on Test M and
  Test W, its own Test-N RMSE (no noise: its bias), ``kkl_opt_latent`` / yardstick, the same
  best over ``ekf_ct`` (the continuous-time EKF, the 0.1 yardstick's form), divergences of the
  learned observers, ``kkl_opt_latent < kkl_contract``, and the §6.3 ratio (Test-W RMSE of
  ``kkl_opt_latent`` trained with R = 10⁻² over R = 1; below 1 the claim holds);
* where the time went: stage 1 (both R), each stage-2 variant (training incl. the LM polish),
  the evaluation's simulations and the run's wall time.

The ratios follow the one divergence rule of ``benchmarks/common.py`` (recomputed here from
each seed's ``metrics.json``): where the yardstick diverged on k trajectories of a test the
ratio is to its RMSE over the others, printed ``f<k>``.

Then the statistics over seeds (median, worst, spread) against the issue's targets: quick
median ≤ 1.15 and worst ≤ 1.25, paper median ≤ 1.08 and worst ≤ 1.15 (best / yardstick,
Test M), Test-N RMSE ≤ max(1.5 × the yardstick's, 0.01) on every seed, no divergence,
``kkl_opt_latent`` below ``kkl_contract`` on every seed.

Run:  python benchmarks/bench_seeds.py [--preset quick] [--systems vdp duffing]
      [--seeds 0 1 2] [--jobs 3] [--root runs/bench_seeds] [--from-runs]

``--from-runs`` prints the tables from the ``metrics.json`` the runs under ROOT already wrote
(e.g. by ``kkl-casadi run SYSTEM --seeds ... --out ROOT/SYSTEM``), without re-evaluating.

With ``--jobs 1`` (default) the seeds run one after the other, each with its trainings on
``kkl_casadi.job.parallel.default_jobs()`` worker processes, as ``kkl-casadi run`` does: the
wall times are those of a fresh run alone. With ``--jobs`` > 1 the runs share the machine.
Every training runs on one torch thread either way, so the numbers do not depend on it.
"""

from __future__ import annotations

import json
from pathlib import Path

from kkl_casadi.job.parallel import default_jobs
from kkl_casadi.job.sweep import summarize, sweep

from common import (LEARNED, arguments, best_over_yardstick, format_ratio, ratio_value,
                    read_metrics, seed_stats, timed)

TARGETS = {"quick": (1.15, 1.25), "paper": (1.08, 1.15), "smoke": (float("inf"),) * 2}


def _f(v, nd=3):
    return "  —  " if v is None else f"{v:.{nd}f}"


def _ratios(run_dir: Path) -> dict:
    """The per-seed ratios of the table, by the rule of benchmarks/common.py."""
    ev = read_metrics(run_dir)["evaluation"]
    out = {t: best_over_yardstick(ev, t, LEARNED) for t in ("M", "W") if t in ev}
    if "N" in ev:   # the noise-free error of the observer one would publish: the Test-M best
        out["N"] = best_over_yardstick(ev, "N", LEARNED, pick="M")
    out["lat"] = best_over_yardstick(ev, "M", ["kkl_opt_latent"])
    if "ekf_ct" in ev.get("M", {}):   # the continuous-time EKF, the 0.1 yardstick's form
        out["ct"] = best_over_yardstick(ev, "M", LEARNED, yardstick="ekf_ct")
    return out


def _times(run_dir: Path) -> dict:
    m = read_metrics(run_dir)
    out = {"stage1": m["stage1"]["train_seconds"]}
    for name, block in m["stage2"]["variants"].items():
        out[name] = block["train_seconds"]
    cmp = run_dir / "compare_R"
    if (cmp / "stage1" / "stage1.json").is_file():
        out["stage1 (other R)"] = json.loads((cmp / "stage1" / "stage1.json").read_text())[
            "train_seconds"]
        for f in sorted((cmp / "stage2").glob("stage2_*.json")):
            b = json.loads(f.read_text())
            out[f"{b['name']} (other R)"] = b["train_seconds"]
    out["evaluation (simulations)"] = sum(r.get("sim_seconds", 0.0)
                                          for t in ("M", "W", "N")
                                          for r in m["evaluation"].get(t, {}).values())
    if "total_seconds" in m:
        out["run wall time"] = m["total_seconds"]
    return out


def report(system: str, s: dict, preset: str) -> None:
    med_t, worst_t = TARGETS[preset]
    print(f"\n== {system}  preset={preset}  seeds={s['seeds']}")
    print(f"  {'seed':>4s} {'best (M)':15s} {'yardstick':9s} {'M':>6s} {'W':>6s} "
          f"{'N rmse':>7s} "
          f"{'lat/yd':>7s} {'M/ekf_ct':>8s} {'div':>4s} {'lat<con':>7s} {'§6.3 W':>7s}")
    per = {r["seed"]: _ratios(Path(r["dir"])) for r in s["per_seed"]}

    def n_rmse(seed):     # Test N: the best observer's own RMSE (no noise: its bias)
        r = per[seed].get("N")
        return "  —  " if r is None or r["rmse"] is None else f"{r['rmse']:.4f}"

    def cell(seed, key):
        r = per[seed].get(key)
        return "  —  " if r is None else format_ratio(r)
    for r in s["per_seed"]:
        claim = r.get("weight_claim") or {}
        q = r["seed"]
        print(f"  {q:>4d} {str(per[q]['M']['best']):15s} {per[q]['M']['yardstick']:9s} "
              f"{cell(q, 'M'):>6s} {cell(q, 'W'):>6s} {n_rmse(q):>7s} {cell(q, 'lat'):>7s} "
              f"{cell(q, 'ct'):>8s} "
              f"{r['learned_diverged']:>4d} {str(r['opt_latent_below_contract']):>7s} "
              f"{_f(claim.get('W_low_over_high')):>7s}")
    o = s["over_seeds"]
    st = {key: seed_stats(ratio_value(p[key]) if key in p else None for p in per.values())
          for key in ("M", "W", "N")}
    for key, label in (("M", "best/yardstick Test M"), ("W", "best/yardstick Test W")):
        if st[key]["n"]:
            print(f"  {label}: median {_f(st[key]['median'])}  worst {_f(st[key]['worst'])}  "
                  f"spread {_f(st[key]['spread'])}")
    m = st["M"]
    # Test N (no noise): the learned observer's own RMSE against max(1.5 × the yardstick's,
    # 0.01) — the yardstick's is the integrators' error alone, so a ratio to it means little
    n_ok = []
    for p in per.values():
        r = p.get("N")
        if r is not None and r["rmse"] is not None and r["yardstick_rmse"] is not None:
            bound = max(1.5 * r["yardstick_rmse"], 0.01)
            n_ok.append((r["rmse"], bound))
    nw = max((v for v, _ in n_ok), default=None)
    n_met = bool(n_ok) and all(v <= b for v, b in n_ok)
    n = len(s["seeds"])
    n_claim = sum(1 for r in s["per_seed"] if r.get("weight_claim"))

    def met(v, target):
        return "MET" if v is not None and v <= target else "NOT met"
    print(f"  targets: median {_f(m['median'])} <= {med_t} "
          f"{met(m['median'], med_t)}; worst {_f(m['worst'])} <= {worst_t} "
          f"{met(m['worst'], worst_t)}; Test N RMSE worst "
          f"{_f(nw, 4)} <= max(1.5 yardstick, 0.01) {'MET' if n_met else 'NOT met'}; "
          f"learned diverged "
          f"{o['learned_diverged']}; opt_latent < contract on {o['opt_latent_below_contract']}"
          f"/{n}; " + (f"§6.3 holds on {o.get('weight_claim_holds', 0)}/{n_claim}" if n_claim
                       else "§6.3 not measured (no comparison-R observer)"))
    print("  time per seed (s):")
    rows = {r["seed"]: _times(Path(r["dir"])) for r in s["per_seed"]}
    keys = list(next(iter(rows.values())))
    print("    " + f"{'':28s}" + "".join(f"{'seed ' + str(k):>10s}" for k in rows))
    for key in keys:
        print("    " + f"{key:28s}" + "".join(f"{rows[k].get(key, float('nan')):10.0f}"
                                              for k in rows))


def main() -> None:
    ap = arguments(__doc__)
    ap.add_argument("--preset", default="quick", choices=sorted(TARGETS))
    ap.add_argument("--systems", nargs="+", default=["vdp", "duffing"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--root", default="runs/bench_seeds")
    ap.add_argument("--from-runs", action="store_true",
                    help="summarize the runs already under ROOT; train and evaluate nothing")
    args = ap.parse_args()
    for system in args.systems:
        with timed() as t:
            root = Path(args.root) / system
            if args.from_runs:
                dirs = {s: root / f"seed_{s}" for s in args.seeds}
                s = summarize({k: read_metrics(d) for k, d in dirs.items()}, dirs)
            else:
                s = sweep(system, args.seeds, jobs=args.jobs, out=root, preset=args.preset,
                          progress=False, run_jobs=default_jobs())
            report(system, s, args.preset)
        print(f"  sweep wall time {t.seconds:.0f} s (jobs={args.jobs})")


if __name__ == "__main__":
    main()
