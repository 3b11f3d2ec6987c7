"""Run a trained run's observers on your own recorded measurements (copy and adapt).

The steps, for the Qube-Servo 2 recordings shipped with the package:

1. Train on the plant (the Qube carries its own protocol, Q and R)::

       kkl-casadi run qube_servo2_theta --preset quick --no-compare-R

2. Run every observer of the run, and the EKF, UKF and ``pgain`` with the same Q and R, on a
   recording: from the command line ``kkl-casadi estimate RUN_DIR --data FILE.csv``, or from
   Python as below, on arrays (the times may be uneven; angles the recording wraps at ±π are
   unwrapped online; errors of periodic states are taken modulo 2π).

For your own plant: a ``SymbolicSystem`` with ``state_names=``, ``output_names=`` (the column
names of your file), ``periodic=`` for angles and ``guess=`` for the initial guess of the
states you do not measure.

Run:  python examples/estimate_recording.py [RUN_DIR] [--recording 2]
"""

from __future__ import annotations

import argparse

import numpy as np

import kkl_casadi
from kkl_casadi import datasets


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?", default="runs/qube_servo2_theta_quick")
    ap.add_argument("--recording", type=int, default=2, help="1 ... 8")
    args = ap.parse_args()
    rec = datasets.qube_servo2_recording(args.recording)   # time, theta, alpha, velocities
    t, y = rec["time"], rec["theta"]                       # the arm angle alone
    reference = {s: rec[s] for s in ("alpha", "theta_dot", "alpha_dot")}
    est = kkl_casadi.estimate(args.run_dir, t, y, reference=reference)
    w0, w1 = est.scores["window"]
    print(f"{rec['name']}: {t.size} samples, scored over t in [{w0:.2f}, {w1:.2f}] s")
    print(f"{'observer':16s}" + "".join(f"{s:>12s}" for s in reference))
    for name in est.xhat:
        cells = "".join("    diverged" if est.scores["rmse"][name][s] is None
                        else f"{est.scores['rmse'][name][s]:12.4f}" for s in reference)
        print(f"{name:16s}{cells}")
    alpha = est.xhat["ekf"][:, est.state_names.index("alpha")]
    print(f"\nthe EKF's pendulum angle at the end: {alpha[-1]:.3f} rad "
          f"(hanging: {np.pi:.3f})")


if __name__ == "__main__":
    main()
