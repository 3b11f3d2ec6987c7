"""The rule that fixes Q and R of the Qube-Servo 2 plants, run on the choice split.

Rule (docs/results.md, "The Qube-Servo 2: Q and R"): the recordings split into a choice half
(the odd ones, 1 3 5 7) and a report half (2 4 6 8, never looked at here).  On the choice
half, from the arm angle alone (``qube_servo2_theta``), each (q, r) of a grid gives
``Q = q·diag(ε, ε, 1, 1)`` (process noise on the accelerations, ε = 1e-3 on the angles) and
``R = r``; its score is the median over the choice recordings of the better of the EKF's and
the UKF's pendulum-angle RMSE (modulo 2π, from the first time + 2 s, against the encoder).
The lowest score wins; ``qube_servo2`` (both angles) takes the same q and ``R = r·I``
(the same encoders, the same model).

Every filter steps by the recorded sample times, from the hanging rest with the arm's
first sample (:func:`kkl_casadi.estimate`'s default guess).

Run:  python benchmarks/experiments/qube_weights.py [--json PATH]
"""

from __future__ import annotations

import itertools
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import arguments, pin_threads, timed, write_json  # noqa: E402

import kkl_casadi  # noqa: E402
from kkl_casadi import datasets, systems  # noqa: E402
from kkl_casadi.evaluation.baselines import EKF, UKF  # noqa: E402

CHOICE = (1, 3, 5, 7)
Q_GRID = (0.1, 1.0, 10.0, 100.0, 1000.0)
R_GRID = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
EPS = 1e-3


def q_matrix(q: float) -> np.ndarray:
    return q * np.diag([EPS, EPS, 1.0, 1.0])


def main():
    ap = arguments(__doc__, json_out=True)
    args = ap.parse_args()
    pin_threads(1)
    sysm = systems.get_system("qube_servo2_theta")
    recs = [datasets.qube_servo2_recording(i) for i in CHOICE]
    rows = []
    with timed() as clock:
        for q, r in itertools.product(Q_GRID, R_GRID):
            obs = {"ekf": EKF(sysm, q_matrix(q), r), "ukf": UKF(sysm, q_matrix(q), r)}
            per = {"ekf": [], "ukf": []}
            for d in recs:
                est = kkl_casadi.estimate(obs, d["time"], d["theta"],
                                          reference={"alpha": d["alpha"]})
                for f in per:
                    v = est.scores["rmse"][f]["alpha"]
                    per[f].append(math.inf if v is None else v)
            med = {f: float(np.median(v)) for f, v in per.items()}
            rows.append({"q": q, "r": r, "median": med, "per_recording": per,
                         "score": min(med.values())})
            print(f"q = {q:7g}  r = {r:7.0e}   median alpha RMSE  ekf {med['ekf']:.4f}  "
                  f"ukf {med['ukf']:.4f}", flush=True)
    best = min(rows, key=lambda row: row["score"])
    print(f"\nchosen on recordings {CHOICE}: q = {best['q']:g}, r = {best['r']:g} "
          f"(score {best['score']:.4f}; ekf per recording "
          + ", ".join(f"{v:.3f}" for v in best["per_recording"]["ekf"]) + "; ukf "
          + ", ".join(f"{v:.3f}" for v in best["per_recording"]["ukf"]) + ")"
          + f"\n{len(rows)} weight pairs in {clock.seconds:.0f} s")
    if args.json:
        write_json(args.json, {"choice": CHOICE, "eps": EPS, "rows": rows, "chosen": best})


if __name__ == "__main__":
    main()
