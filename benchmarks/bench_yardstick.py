"""The yardstick of every catalogue plant: the three filters with the same Q, R and S₀, side by
side, and the cases where a filter was said to fail.

For each plant (its catalogue weights, the protocol's 100 trajectories of ``--seed``) this
prints the Test M / W / N RMSE and the diverged count of the sampled-data EKF (``ekf``), the
UKF (``ukf``) and the continuous-time EKF (``ekf_ct``), and which of them is the yardstick
(the lowest RMSE, :mod:`kkl_casadi.evaluation.yardstick`).  No training: the filters need only
the model.  Then the stress cases of the "EKF fails" claims: Lorenz with R = 1 and
``vdp_cubic`` with R = 10⁻², where a claim survives only if every filter fails.

Run:  python benchmarks/bench_yardstick.py [--plants vdp duffing ...] [--n-traj 100]
      [--seed 0]
"""

from __future__ import annotations

import math

from common import arguments, pin_threads, timed

from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.yardstick import FILTERS, yardstick_name
from kkl_casadi.systems import get_system
from kkl_casadi.weights import plant_weights

PLANTS = ("vdp", "duffing", "vdp_cubic", "lorenz", "rossler", "quadtank", "forced_vdp",
          "quadtank_pumps")
#: (plant, R) of the claims that the EKF fails where a learned observer does not
STRESS = (("lorenz", 1.0), ("vdp_cubic", 1e-2))


def _cell(m: dict) -> str:
    r = m["rmse"]
    txt = "inf" if r is None or not math.isfinite(r) else f"{r:.4f}"
    return f"{txt}" + (f" ({m['diverged']} div)" if m["diverged"] else "")


def one(name: str, R, n_traj: int, seed: int) -> None:
    system = get_system(name)
    Q, Rm = plant_weights(system, None, R)
    obs = {"ekf": EKF(system, Q, Rm), "ukf": UKF(system, Q, Rm),
           "ekf_ct": EKFContinuous(system, Q, Rm)}
    with timed() as t:
        ev = evaluate_observers(system, obs, test=("M", "W", "N"), n_traj=n_traj, seed=seed,
                                progress=False, keep_trajectories=False)
    label = f"{name} (R = {Rm.ravel()[0]:g})"
    for test in ("M", "W", "N"):
        block = ev.block[test]
        cells = "  ".join(f"{_cell(block[f]):>18s}" for f in FILTERS)
        print(f"{label:28s} {test}  {cells}   yardstick {yardstick_name(block)}")
        label = ""
    print(f"{'':28s}    ({t.seconds:.0f} s)")


def main() -> None:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--plants", nargs="+", default=list(PLANTS))
    ap.add_argument("--n-traj", type=int, default=100)
    ap.add_argument("--no-stress", action="store_true", help="skip the stress cases")
    args = ap.parse_args()
    pin_threads(args.threads)
    print(f"Test RMSE over t in [15, 30] s, {args.n_traj} trajectories, protocol seed "
          f"{args.seed}, catalogue Q and R unless said")
    print(f"{'plant':28s} T  " + "  ".join(f"{f:>18s}" for f in FILTERS))
    for name in args.plants:
        one(name, None, args.n_traj, args.seed)
    if not args.no_stress:
        print("\nstress cases of the 'EKF fails' claims:")
        for name, R in STRESS:
            one(name, R, args.n_traj, args.seed)


if __name__ == "__main__":
    main()
