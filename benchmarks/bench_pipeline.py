"""The main job's numbers (issue 6): the metrics table for VdP and reverse Duffing.

Runs ``kkl_casadi.job.pipeline.run`` (resuming from ``runs/bench_<system>_<preset>`` when present)
and prints, side by side, Test-M / Test-W RMSE with bootstrap intervals, convergence time,
divergences, and the ratios the paper's claims are about:
``kkl_opt / kkl_contract``, ``kkl_opt / kkl_heuristic`` (effect of ℓ_opt), and
``min(kkl_opt, kkl_opt_latent) / ekf`` (our target: ≤ 1.15); a ratio to an observer that
diverged on a trajectory follows the rule of ``benchmarks/common.py`` (``f<k>`` or ``—``).

Run:  python benchmarks/bench_pipeline.py [--preset quick] [--systems vdp duffing] [--seed 0]
"""

from __future__ import annotations

from kkl_casadi.job import pipeline

from common import arguments, best_over_yardstick, format_ratio, timed


def _f(v, nd=4):
    return "  —   " if v is None else f"{v:.{nd}f}"


def table(m: dict) -> None:
    ev = m["evaluation"]
    print(f"\n== {m['system']}  preset={m['preset']}  seed={m['seed']}  "
          f"(total {m.get('total_seconds', 0):.0f} s)")
    print(f"  {'observer':15s} {'RMSE M':>8s} {'95% CI M':>17s} {'conv M':>7s} {'div M':>5s} "
          f"{'RMSE W':>8s} {'div W':>5s}")
    for name, r in ev["M"].items():
        w = ev["W"][name]
        ci = r.get("rmse_ci") or [None, None]
        print(f"  {name:15s} {_f(r['rmse']):>8s} [{_f(ci[0])}, {_f(ci[1])}] "
              f"{_f(r['conv_time_median'], 2):>7s} {r['diverged']:5d} {_f(w['rmse']):>8s} "
              f"{w['diverged']:5d}")
    def ratio(num, den, test="M"):  # the one divergence rule (benchmarks/common.py)
        return format_ratio(best_over_yardstick(ev, test, learned=num, yardstick=den))
    print(f"  ratios (Test M RMSE): kkl_opt/kkl_contract = {ratio(['kkl_opt'], 'kkl_contract')}"
          f", kkl_opt/kkl_heuristic = {ratio(['kkl_opt'], 'kkl_heuristic')}, "
          f"best(kkl_opt, kkl_opt_latent)/ekf = {ratio(['kkl_opt', 'kkl_opt_latent'], 'ekf')} "
          f"(target <= 1.15), pgain/ekf = {ratio(['pgain'], 'ekf')}")
    W = {k: v["rmse"] for k, v in ev["W"].items()}
    for base in ("kkl_opt", "pgain", "ekf"):
        Rc = [k for k in W if k.startswith(base + "_R")]
        if Rc:
            print(f"  §6.3 (Test W RMSE): {base} with R = {m['R']} -> {W[base]:.4f}, "
                  f"{Rc[0]} -> {W[Rc[0]]:.4f} (ratio {ratio([Rc[0]], base, 'W')})")
    s1 = m["stage1"]
    print(f"  stage 1: residual MSE {s1['pdre_residual_mse']:.3g}, lambda_min "
          f"{s1['lambda_min_pinv']:.3g}, equilibrium ARE rel. err "
          f"{s1['equilibrium_are_rel_err']}, {s1['train_seconds']:.0f} s")
    for name, b in m["stage2"]["variants"].items():
        if name == "kkl_regress":   # no PDE losses: its filter rates and fit
            lam = b.get("eigenvalues") or [float("nan")]
            print(f"  {name:23s} rates {min(lam):.3g}..{max(lam):.3g} /s (ω {b['omega']:.3g}), "
                  f"held-out τ̂ RMS {b['fit']['tau_rms']:.3g}  {b['train_seconds']:.0f} s")
            continue
        print(f"  stage 2 {name:15s} l_pde {b['l_pde']:.3g}  l_inv {b['l_inv']:.3g}  "
              f"l_opt {b.get('l_opt')}  l_opt_rel {b.get('l_opt_rel')}  "
              f"{b['train_seconds']:.0f} s")
    c = ev.get("contraction", {})
    print(f"  latent contraction: certified {c.get('certified_rate')}, observed median "
          f"{c.get('observed_rate_median')}, bound holds {c.get('bound_holds')}")


def main():
    ap = arguments(__doc__, seed=0)
    ap.add_argument("--preset", default="quick", choices=["smoke", "quick", "paper"])
    ap.add_argument("--systems", nargs="+", default=["vdp", "duffing"])
    args = ap.parse_args()
    for name in args.systems:
        with timed() as t:
            m = pipeline.run(name, preset=args.preset, seed=args.seed,
                             out=f"runs/bench_{name}_{args.preset}", progress=False)
        m.setdefault("total_seconds", t.seconds)
        table(m)


if __name__ == "__main__":
    main()
