"""Where the EKF fails: convergence counts of every observer, with the UKF and an MHE beside it.

On a run directory of ``kkl-casadi run SYSTEM`` (default system: ``vdp_cubic``, Van der Pol
with the cubic sensor y = x₁³, quick preset) this benchmark re-simulates the standard protocol
(the run's seed, its initial states x₀, x̂₀ ~ U(init box)) under Test N (no noise) and Test M
and counts, for every observer, the trajectories that

* **converge**: |x̂ − x| < 0.5 from t = 15 s on (the convergence time of the protocol ≤ 15 s),
* **diverge**: |x̂| > 100 or non-finite (the protocol's divergence bound),
* are **wrong**: neither (e.g. locked onto a wrong state, or too slow),

with the median convergence time and the RMSE over the converged trajectories (window
[15, 30] s), and the cost of one observer step for one trajectory (µs, CPU, 300 steps timed).

Observers: the run's learned KKL observers (R of the run; ``kkl_opt_latent`` also with the
comparison R) and baselines with both weights — the sampled-data EKF (``ekf``), the
continuous-time EKF (``ekf_ct``), the UKF (:class:`~kkl_casadi.evaluation.baselines.UKF`),
the P̂⁻¹-gain observer — the open loop, and the CasADi/IPOPT moving-horizon
estimator (:class:`~kkl_casadi.evaluation.mhe.MHE`, window 10 samples) on the first
``--mhe-traj`` trajectories only (it solves one NLP per sample; the EKF on the same subset is
printed next to it).

Run:  kkl-casadi run vdp_cubic --preset quick --out runs/vdp_cubic
      python benchmarks/bench_ekf_failure.py --run runs/vdp_cubic [--mhe-traj 20]
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, OpenLoop, PGain
from kkl_casadi.evaluation.metrics import convergence_times, diverged_mask, per_trajectory_mse
from kkl_casadi.evaluation.mhe import MHE
from kkl_casadi.evaluation.plant import draw_initial_states, noise_seed, simulate_plant
from kkl_casadi.job.pipeline import COMPARE, compare_name, comparison_weight

from common import (LEARNED, add_run_argument, arguments, baselines, load_learned, load_run,
                    load_stage1, timed, write_json)

DT, HORIZON, T_CONV, THRESHOLD, BOUND = 0.01, 30.0, 15.0, 0.5, 100.0


def _observers(system, run: Path, Q, R, preset: str):
    obs = load_learned(run, system, LEARNED)
    info = load_stage1(run)
    R2 = comparison_weight(R)
    cmp = run / "compare_R"
    if (cmp / "stage1").is_dir():
        info2 = load_stage1(cmp)
        for name, o in load_learned(cmp, system, COMPARE[preset], missing_ok=True).items():
            obs[compare_name(R2, name)] = o
        obs[compare_name(R2, "pgain")] = PGain(system, info2, R2)
    obs.update(baselines(system, info, Q, R))
    obs[compare_name(R2, "ekf")] = EKF(system, Q, R2)
    obs[compare_name(R2, "ekf_ct")] = EKFContinuous(system, Q, R2)
    obs["ukf"] = UKF(system, Q, R)
    obs[compare_name(R2, "ukf")] = UKF(system, Q, R2)
    obs["open_loop"] = OpenLoop(system)
    return obs


def _counts(x, xhat, t) -> dict:
    ct = convergence_times(x, xhat, t, THRESHOLD)
    div = diverged_mask(xhat, BOUND)
    conv = (ct <= T_CONV) & ~div
    mse = per_trajectory_mse(x, xhat, t, (T_CONV, HORIZON))
    return {"n": int(len(ct)), "converged": int(conv.sum()), "diverged": int(div.sum()),
            "wrong": int((~conv & ~div).sum()),
            "conv_time_median": float(np.median(ct[conv])) if conv.any() else math.inf,
            "rmse_converged": float(np.sqrt(np.mean(mse[conv]))) if conv.any() else math.inf}


def _step_cost(obs, y1, x1) -> float:
    with torch.no_grad(), timed() as t:
        obs.simulate(y1, x1, DT)
    return 1e6 * t.seconds / y1.shape[1]


def main(argv=None) -> int:
    ap = arguments(__doc__, json_out=True)
    add_run_argument(ap, default=Path("runs/vdp_cubic_quick"))
    ap.add_argument("--n-traj", type=int, default=100)
    ap.add_argument("--mhe-traj", type=int, default=20)
    ap.add_argument("--mhe-horizon", type=int, default=10)
    ap.add_argument("--tests", nargs="+", default=["N", "M"])
    a = ap.parse_args(argv)
    run = load_run(a.run)
    system, Q, R, seed = run.system, run.Q, run.R, run.seed
    obs = _observers(system, a.run, Q, R, run.preset)
    x0, xh0 = draw_initial_states(system, a.n_traj, seed)
    table: dict = {}
    for test in a.tests:
        plant = simulate_plant(system, x0, test, dt=DT, horizon=HORIZON,
                               seed=noise_seed(seed, test))
        x, y, t = plant.x, plant.y, plant.t
        rows = {}
        for name, o in obs.items():
            with torch.no_grad():
                xs = o.simulate(y, xh0, DT)
            rows[name] = _counts(x, xs, t)
            rows[name]["us_per_step"] = _step_cost(o, y[:1, :300], xh0[:1])
        m = a.mhe_traj
        mhe = MHE(system, Q, R, horizon=a.mhe_horizon)
        xs = mhe.simulate(y[:m], xh0[:m], DT)
        rows[f"mhe (first {m})"] = dict(_counts(x[:m], xs, t),
                                        us_per_step=1e6 * mhe.seconds_per_step,
                                        ipopt_failures=mhe.failures)
        with torch.no_grad():
            rows[f"ekf (first {m})"] = dict(_counts(x[:m], obs["ekf"].simulate(y[:m], xh0[:m],
                                                                               DT), t),
                                            us_per_step=rows["ekf"]["us_per_step"])
        table[test] = rows
        print(f"\n{system.name}, Test {test}: {a.n_traj} trajectories from the initial box "
              f"(seed {seed}), converged = |x̂ − x| < {THRESHOLD} from t = {T_CONV} s")
        print(f"{'observer':24s} {'conv':>5s} {'div':>5s} {'wrong':>5s} {'t_conv':>7s} "
              f"{'RMSE conv':>10s} {'µs/step':>9s}")
        for name, r in rows.items():
            print(f"{name:24s} {r['converged']:5d} {r['diverged']:5d} {r['wrong']:5d} "
                  f"{r['conv_time_median']:7.2f} {r['rmse_converged']:10.4f} "
                  f"{r['us_per_step']:9.1f}")
    write_json(a.json, table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
