"""Learned observers against the EKF and the UKF on the real Qube-Servo 2 recordings.

For each output choice (``qube_servo2_theta``: the arm angle alone; ``qube_servo2``: both
angles) a trained run folder is given.  Every observer of the run runs on each recording with
:func:`kkl_casadi.estimate` (the recorded sample times, the default guess: the arm's and, with
both angles, the pendulum's first sample, the hanging rest otherwise), and is scored from the
first time + 2 s against the encoders (angles, modulo 2π) and the device's own velocity
estimates.

The split (docs/results.md, "The Qube-Servo 2"): recordings 1 3 5 7 choose (Q and R were
fixed there, ``benchmarks/experiments/qube_weights.py``, and here the learned variant to
deploy: the lowest median RMSE of the hidden angle — α from the arm alone, α̇ with both
angles); recordings 2 4 6 8 report.  The table per recording and output choice: the RMSE of
α, θ̇, α̇; the median and worst over the report recordings; whether the estimate of α held
(error below 0.5 rad for all t ≥ first time + 3 s) and when it converged (the first time after
which the α error stays below 0.2 rad).  Target (issue 42): from the arm alone, the chosen
observer's median α RMSE ≤ 1.2 × the better of the EKF's and the UKF's medians, every
recording held.

Run:  python benchmarks/bench_real.py --theta RUN_DIR [--both RUN_DIR] [--figure DIR]
      [--json PATH]
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np

from common import arguments, pin_threads, timed, write_json

import kkl_casadi
from kkl_casadi import datasets
from kkl_casadi.evaluation.recorded import state_error

CHOICE, REPORT = (1, 3, 5, 7), (2, 4, 6, 8)
FILTERS = ("ekf", "ukf")
STATES = ("theta", "alpha", "theta_dot", "alpha_dot")
HOLD, CONVERGED = 0.5, 0.2


def _score(run: Path, index: int, y_names) -> dict:
    d = datasets.qube_servo2_recording(index)
    t = d["time"]
    y = np.stack([d[n] for n in y_names], -1)
    with timed() as clock:
        est = kkl_casadi.estimate(run, t, y, reference={s: d[s] for s in STATES})
    out = {"seconds": clock.seconds, "rmse": est.scores["rmse"], "held": {}, "converged": {}}
    for obs, xh in est.xhat.items():
        if obs in est.diverged:
            out["held"][obs], out["converged"][obs] = False, math.inf
            continue
        e = np.abs(state_error(xh[:, 1], d["alpha"], True))
        out["held"][obs] = bool(np.all(e[t >= t[0] + 3.0] < HOLD))
        above = np.flatnonzero(e >= CONVERGED)
        out["converged"][obs] = (0.0 if above.size == 0 else math.inf if above[-1] == t.size - 1
                                 else float(t[above[-1] + 1] - t[0]))
    return out


def _median(vals):
    vals = [math.inf if v is None else v for v in vals]
    return statistics.median(vals), max(vals)


def _choice(rows: dict, learned, hidden: str) -> str:
    """The learned variant with the lowest median RMSE of the hidden state on the choice
    recordings."""
    med = {o: _median([rows[i]["rmse"][o][hidden] for i in CHOICE])[0] for o in learned}
    return min(med, key=lambda o: (med[o], learned.index(o)))


def bench(run: Path, y_names, hidden: str) -> dict:
    rows = {i: _score(run, i, y_names) for i in CHOICE + REPORT}
    names = list(rows[REPORT[0]]["rmse"])
    learned = [o for o in names if o.startswith("kkl_")]
    chosen = _choice(rows, learned, hidden)
    print(f"\n{run} (y = {', '.join(y_names)}): chosen on recordings "
          f"{' '.join(map(str, CHOICE))}: {chosen}")
    print(f"  RMSE from the first time + 2 s on the report recordings (α modulo 2π; θ̇, α̇ "
          f"against the device's estimates); held: |α error| < {HOLD} for t ≥ t0 + 3 s; "
          f"conv: first time after which it stays below {CONVERGED}")
    head = f"  {'recording':10s} {'observer':15s}" + "".join(f"{s:>11s}" for s in STATES[1:])
    print(head + f"{'held':>6s}{'conv s':>8s}")
    for i in REPORT:
        for o in names:
            r = rows[i]
            vals = "".join(f"{'—':>11s}" if r["rmse"][o][s] is None else
                           f"{r['rmse'][o][s]:11.4f}" for s in STATES[1:])
            conv = r["converged"][o]
            print(f"  {'qube_free_%02d' % i:10s} {o:15s}{vals}{'yes' if r['held'][o] else 'NO':>6s}"
                  f"{conv:8.2f}")
    summary = {}
    for o in names:
        summary[o] = {s: dict(zip(("median", "worst"),
                                  _median([rows[i]["rmse"][o][s] for i in REPORT])))
                      for s in STATES}
        summary[o]["held"] = sum(rows[i]["held"][o] for i in REPORT)
    print(f"\n  {'median (worst)':26s}" + "".join(f"{s:>18s}" for s in STATES[1:])
          + f"{'held':>7s}")
    for o in names:
        cells = "".join(f"{summary[o][s]['median']:9.4f} ({summary[o][s]['worst']:6.3f})"
                        for s in STATES[1:])
        print(f"  {o:26s}{cells}{summary[o]['held']:>4d}/{len(REPORT)}")
    yard = min(FILTERS, key=lambda f: summary[f][hidden]["median"])
    ratio = summary[chosen][hidden]["median"] / summary[yard][hidden]["median"]
    print(f"\n  {chosen} (chosen) / {yard} (the better filter), median {hidden} RMSE: "
          f"{ratio:.3f}; {chosen} held on {summary[chosen]['held']} of {len(REPORT)}")
    return {"run": str(run), "y": list(y_names), "hidden": hidden, "chosen": chosen,
            "yardstick": yard, "ratio": ratio, "summary": summary,
            "rows": {str(i): r for i, r in rows.items()}}


def main():
    ap = arguments(__doc__, json_out=True)
    ap.add_argument("--theta", required=True, type=Path,
                    help="run folder of qube_servo2_theta (the arm angle alone)")
    ap.add_argument("--both", type=Path, default=None,
                    help="run folder of qube_servo2 (both angles)")
    ap.add_argument("--figure", type=Path, default=None,
                    help="write kkl-casadi estimate's files for recording 2 here")
    args = ap.parse_args()
    pin_threads(1)
    out = {"theta": bench(args.theta, ("theta",), "alpha")}
    if args.both is not None:
        out["both"] = bench(args.both, ("theta", "alpha"), "alpha_dot")
    if args.figure is not None:
        from kkl_casadi.job.estimate import estimate_file
        estimate_file(args.theta, datasets.qube_servo2_files()[1], out=args.figure)
        print(f"\nfigure: {args.figure / 'estimate.png'}")
    write_json(args.json, out)


if __name__ == "__main__":
    main()
