"""The UKF against the EKF with the same Q, R on Van der Pol, with and without a known input.

Run::

    python benchmarks/bench_ukf.py [--n-traj 20] [--Q 1 0.1] [--seed 0]

For ``vdp`` and ``forced_vdp`` and each process weight ``--Q`` (R = 1, S₀ = I), it prints
the Test-M RMSE of :class:`~kkl_casadi.evaluation.EKF` and :class:`~kkl_casadi.evaluation.UKF`
on the same ``--n-traj`` trajectories of the standard protocol, their ratio, and the largest
|x̂₁| of the UKF's estimate against that of the true state over the scoring window (an
unscented prediction averages the Van der Pol drift over the sigma-point spread, which damps
the predicted orbit when S is large; ``tests/test_evaluation_ukf_reference.py`` checks the
filter itself against filterpy's).
"""

from __future__ import annotations

from common import arguments, pin_threads

from kkl_casadi import evaluate_observers, systems
from kkl_casadi.evaluation import EKF, UKF


def main():
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--n-traj", type=int, default=20, help="trajectories per test")
    ap.add_argument("--Q", type=float, nargs="+", default=[1.0, 0.1], help="process weights")
    args = ap.parse_args()
    pin_threads(args.threads)
    print(f"Test M, {args.n_traj} trajectories, seed {args.seed}, R = 1, S0 = I")
    print(f"{'plant':12s} {'Q':>5s} {'ekf':>8s} {'ukf':>8s} {'ukf/ekf':>8s} "
          f"{'max|x1| ukf':>12s} {'max|x1| true':>13s}")
    for name in ("vdp", "forced_vdp"):
        plant = systems.get_system(name)
        for q in args.Q:
            ev = evaluate_observers(plant, {"ekf": EKF(plant, q, 1.0), "ukf": UKF(plant, q, 1.0)},
                                    test="M", n_traj=args.n_traj, seed=args.seed,
                                    progress=False, keep_trajectories=True)
            m = ev.block["M"]
            run = ev.runs["M"]
            win = run.plant.t >= ev.block["protocol"]["t_window"][0]
            x1_true = float(run.plant.x[:, win, 0].abs().amax(1).mean())
            x1_ukf = float(run.estimates["ukf"][:, win, 0].abs().amax(1).mean())
            e, u = m["ekf"]["rmse"], m["ukf"]["rmse"]
            print(f"{name:12s} {q:5g} {e:8.4f} {u:8.4f} {u / e:8.2f} {x1_ukf:12.3f} "
                  f"{x1_true:13.3f}", flush=True)


if __name__ == "__main__":
    main()
