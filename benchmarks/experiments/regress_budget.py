"""How long and on how much data a regression KKL must be fitted (the quick preset of
``kkl_regress`` in a run, ``kkl_casadi/options/regress.py``).

Fits the bank ``λ ∈ [s ω, 10 s ω]`` (``2 nx + 1`` rates) of a catalogue plant with
``fit_regression_kkl`` under each budget given (trajectories, iterations, batch, lr, dtype) and
prints the Test-M RMSE of each fit on 50 validation trajectories of their own seed
(``validation_seed(0, "x")``, never a test's) beside the sampled-data EKF with the plant's Q,
R on the same trajectories::

    python benchmarks/experiments/regress_budget.py --system rossler --omega 1.0556 \\
        --budget 0.2:100:12000:1024:1e-2:float32 0.4:100:12000:1024:1e-2:float32

each budget ``SCALE:N_TRAJ:ITERS:BATCH:LR:DTYPE``; the training horizon is
``6/λ_min + 30/ω`` seconds. ``--omega`` is the output rate the run measures (its
``stage2_kkl_regress.json``). One heavy job at a time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from kkl_casadi.evaluation.baselines import EKF
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.evaluation.plant import validation_seed
from kkl_casadi.kkl.regress import default_eigenvalues, fit_regression_kkl
from kkl_casadi.systems import get_system


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--system", default="rossler")
    ap.add_argument("--omega", type=float, required=True)
    ap.add_argument("--budget", nargs="+", required=True,
                    metavar="SCALE:N_TRAJ:ITERS:BATCH:LR:DTYPE")
    ap.add_argument("--val-traj", type=int, default=50)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    system = get_system(args.system)
    obs = {"ekf": EKF(system, system.weights["Q"], system.weights["R"])}
    for b in args.budget:
        s, n, iters, batch, lr, dtype = b.split(":")
        lam = default_eigenvalues(system.nx, float(s) * args.omega, 10 * float(s) * args.omega)
        t0 = time.perf_counter()
        obs[b] = fit_regression_kkl(system, eigenvalues=lam, n_traj=int(n), iters=int(iters),
                                    batch=int(batch), lr=float(lr), dtype=dtype,
                                    horizon=float(np.ceil(6 / lam[0] + 30 / args.omega)),
                                    progress=False)
        print(f"{b}: fitted in {time.perf_counter() - t0:.0f} s, held-out τ̂ RMS "
              f"{obs[b].fit['tau_rms']:.4g}", flush=True)
    ev = evaluate_observers(system, obs, test=("M", "N"), seed=validation_seed(0, "x"),
                            n_traj=args.val_traj, keep_trajectories=False, n_boot=1,
                            progress=False)
    for name in obs:
        print(f"{name:40s} Test M {ev.block['M'][name]['rmse']:.4f}  "
              f"Test N {ev.block['N'][name]['rmse']:.4f}")


if __name__ == "__main__":
    main()
