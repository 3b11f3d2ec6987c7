"""The KKL observer with fixed filters fitted by regression (``kkl_regress``) against the EKF.

``kkl_casadi.kkl.regress``: ``ż = F z + G y`` with ``F = −diag(λ)`` fixed, ``T̂`` and ``τ̂``
fitted by least squares on simulated noise-free pairs ``(x(t), z(t))``.  Per system:

1. **Selection** of the filter rates on validation trajectories (50 per test, seed
   ``--val-seed``, default 9001): one fit per range ``λ ∈ [a, b]`` of ``--ranges`` (``2 nx + 1``
   rates spaced geometrically), with the selection's own training seed ``--select-seed``;
   the range with the lowest Test-M RMSE is kept.  Printed: Test M, N, W over the EKF's.
2. **Report** on the standard test trajectories (the protocol of ``kkl-casadi run``: 100 per
   test, test seed = run seed) for each training seed of ``--seeds``: RMSE on Test M, W, N,
   over the EKF's (same plant weights Q, R as the job), trajectories settled and diverged,
   median convergence time, the fit's held-out RMS and its time.  Where the EKF diverges on
   some trajectories (``|x̂| > 100``), the ratios are to its RMSE over the others, printed
   e.g. ``1.234f1`` (1 diverged; the rule of ``benchmarks/common.py``).  With ``--runs ROOT`` the
   best learned observer of the paper's method from ``ROOT/<system>/seed_<s>/metrics.json``
   (or ``ROOT/<system>/metrics.json`` of that seed; ``kkl-casadi run`` on the same test
   trajectories) is printed beside it.
3. Statistics over the training seeds: median, worst and spread of ``kkl_regress`` / EKF.

Run:  python benchmarks/bench_regress.py [--systems rossler lorenz] [--seeds 0 1 2]
      [--ranges 0.1:1 0.2:2 0.5:5 1:10] [--iters 12000] [--horizon 80] [--burn B]
      [--runs ROOT]

Each fit runs on the torch threads of the process (``OMP_NUM_THREADS``); the fit times are
those of this machine alone when nothing else runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kkl_casadi.evaluation.baselines import EKF
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.kkl.regress import default_eigenvalues, fit_regression_kkl
from kkl_casadi.systems import get_system
from kkl_casadi.weights import plant_weights

from common import (LEARNED, TESTS, arguments, best_over_yardstick, format_ratio, merged,
                    ratio_value, read_metrics, rmse_cell, seed_stats, timed)


def _range(spec: str) -> tuple[float, float]:
    a, _, b = spec.partition(":")
    lo, hi = float(a), float(b)
    if not (0 < lo < hi):
        raise SystemExit(f"--ranges: {spec!r} is not 'a:b' with 0 < a < b")
    return lo, hi


def _fit(system, lam, seed, args):
    return fit_regression_kkl(system, eigenvalues=lam, seed=seed, iters=args.iters,
                              n_traj=args.n_traj, horizon=args.horizon, burn=args.burn,
                              progress=False)


def _run_best(root: Path | None, system: str, seed: int) -> dict | None:
    """The run's best learned observer (by Test M) over its EKF per test, or None."""
    if root is None:
        return None
    d = root / system / f"seed_{seed}"
    if not (d / "metrics.json").is_file():   # a single run, ROOT/<system>/metrics.json
        d = root / system
    if not (d / "metrics.json").is_file():
        return None
    m = read_metrics(d)
    if m.get("seed") != seed:
        return None
    ev = m["evaluation"]
    r = {t: best_over_yardstick(ev, t, LEARNED, pick="M") for t in TESTS}
    return {"name": r["M"]["best"], **{t: format_ratio(r[t]) for t in TESTS},
            "ekf_M": rmse_cell(ev["M"]["ekf"]), "preset": m.get("preset")}


def _stats(v: list[float | None]) -> str:
    s = seed_stats(v)
    if not s["n"]:
        return "no ratio"
    return f"median {s['median']:.3f}  worst {s['worst']:.3f}  spread {s['spread']:.3f}"


def bench(name: str, args) -> None:
    system = get_system(name)
    Q, R = plant_weights(system)
    ekf = EKF(system, Q, R)
    val = dict(n_traj=50, seed=args.val_seed, test=TESTS, progress=False)
    ref = evaluate_observers(system, {"ekf": ekf}, **val).block
    print(f"\n=== {name} (nx={system.nx}, ny={system.ny}; Q = {np.diag(Q).tolist()}, "
          f"R = {np.diag(R).tolist()}); selection on validation seed {args.val_seed}, "
          f"training seed {args.select_seed}: ekf "
          + ", ".join(f"{t} {rmse_cell(ref[t]['ekf'])}" for t in TESTS), flush=True)
    scores = {}
    for spec in args.ranges:
        lo, hi = _range(spec)
        lam = default_eigenvalues(system.nx, lo, hi)
        obs = _fit(system, lam, args.select_seed, args)
        e = merged(ref, evaluate_observers(system, {"k": obs}, **val).block)
        r = {t: best_over_yardstick(e, t, learned=["k"]) for t in TESTS}
        score = ratio_value(r["M"])
        scores[spec] = float("inf") if score is None else score
        print(f"  λ in [{lo:g}, {hi:g}]: "
              + ", ".join(f"{t} {format_ratio(r[t])}" for t in TESTS)
              + f" (/ ekf); held-out τ̂ RMS {obs.fit['tau_rms']:.3g}, burn "
              f"{obs.fit['burn']:.3g} s, fit "
              f"{obs.fit['train_seconds']:.0f} s", flush=True)
    chosen = min(scores, key=scores.get)
    lam = default_eigenvalues(system.nx, *_range(chosen))
    print(f"  chosen: λ in [{chosen.replace(':', ', ')}] ({2 * system.nx + 1} rates per output)")
    print(f"  {'seed':>4s} {'M':>7s} {'W':>7s} {'N':>7s} {'ekf M':>7s} {'M/ekf':>7s} "
          f"{'W/ekf':>7s} {'N/ekf':>7s} {'settled':>7s} {'div':>5s} {'t_conv':>6s} "
          f"{'τ̂ rms':>7s} {'fit s':>6s} | run's best learned: M/ekf W/ekf N/ekf")
    ratios = {t: [] for t in TESTS}
    marked = {t: 0 for t in TESTS}
    for seed in args.seeds:
        with timed() as clock:
            obs = _fit(system, lam, seed, args)
            ev = evaluate_observers(system, {"kkl_regress": obs, "ekf": ekf}, seed=seed,
                                    n_traj=100, test=TESTS, progress=False).block
        k = {t: ev[t]["kkl_regress"] for t in TESTS}
        # where the EKF diverges on some trajectories its protocol RMSE is inf: the ratio is
        # to its RMSE over the others, marked f<k> (benchmarks/common.py)
        r = {t: best_over_yardstick(ev, t, learned=["kkl_regress"]) for t in TESTS}
        for t in TESTS:
            ratios[t].append(ratio_value(r[t]))
            marked[t] += r[t]["ratio"] is None and r[t]["ratio_finite"] is not None
        div = sum(k[t]["diverged"] for t in ("M", "W"))
        run = _run_best(args.runs, name, seed)
        side = "—" if run is None else (f"{run['name']} {run['M']} {run['W']} "
                                        f"{run['N']} (ekf M {run['ekf_M']}, "
                                        f"{run['preset']} preset)")
        print(f"  {seed:4d} {k['M']['rmse']:7.4f} {k['W']['rmse']:7.4f} {k['N']['rmse']:7.4f} "
              f"{rmse_cell(ev['M']['ekf']):>7s} {format_ratio(r['M']):>7s} "
              f"{format_ratio(r['W']):>7s} {format_ratio(r['N']):>7s} "
              f"{k['M']['converged']:7d} {div:5d} {k['M']['conv_time_median']:6.2f} "
              f"{obs.fit['tau_rms']:7.3g} {clock.seconds:6.0f} | {side}",
              flush=True)
    for t in TESTS:
        note = (f" ({marked[t]} of {len(args.seeds)} to the EKF over its non-diverged "
                "trajectories)") if marked[t] else ""
        print(f"  over seeds {list(args.seeds)}, kkl_regress / ekf, Test {t}: "
              f"{_stats(ratios[t])}{note}")


def main() -> None:
    ap = arguments(__doc__)
    ap.add_argument("--systems", nargs="+", default=["rossler", "lorenz"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--ranges", nargs="+", default=["0.1:1", "0.2:2", "0.5:5", "1:10"])
    ap.add_argument("--iters", type=int, default=12000)
    ap.add_argument("--n-traj", type=int, default=200)
    ap.add_argument("--horizon", type=float, default=80.0,
                    help="length of each training trajectory (s)")
    ap.add_argument("--burn", type=float, default=None,
                    help="training pairs from t >= burn (default 6 / λ_min)")
    ap.add_argument("--val-seed", type=int, default=9001)
    ap.add_argument("--select-seed", type=int, default=100)
    ap.add_argument("--runs", type=Path, default=None,
                    help="ROOT with ROOT/<system>/seed_<s>/metrics.json of kkl-casadi runs")
    args = ap.parse_args()
    for name in args.systems:
        bench(name, args)


if __name__ == "__main__":
    main()
