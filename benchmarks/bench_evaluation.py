"""Cost of the Monte-Carlo evaluation: the tests stacked in one rollout against one rollout per
test, and one torch thread against the machine's default.

Run::

    python benchmarks/bench_evaluation.py [--system vdp] [--n-traj 6 100] [--run DIR]

The observers are those of a finished run directory (``--run``, from ``kkl-casadi run``), or,
without it, ``kkl_opt_latent`` and ``kkl_contract`` trained here on the smoke preset (seconds),
plus the EKF and ``pgain`` on that run's P̂⁻¹.  For each ``--n-traj`` it times
:func:`~kkl_casadi.evaluation.metrics.evaluate_observers` on Test M, W and N:

* ``stacked``: one call with the three tests (each observer simulated once on the trajectories
  of all tests stacked along the batch, as the job does),
* ``per test``: three calls with one test each (one rollout per test and observer),

each on one torch thread and on the default count, and prints the seconds, the ratios, and the
largest relative difference between the RMSEs of the two ways (the trajectories are
independent, so they agree to rounding).  Use it on an otherwise idle machine: threads that
wait on each other are slow exactly when other processes share the cores.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from kkl_casadi.device import torch_threads
from kkl_casadi.evaluation.baselines import EKF, PGain
from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.kkl import train_observer
from kkl_casadi.riccati import train_info_inv
from kkl_casadi.systems import get_system

from common import TESTS, add_run_argument, arguments, load_learned, load_stage1, timed

VARIANTS = ("kkl_opt_latent", "kkl_contract")


def observers_of(system, run: Path | None):
    if run is None:
        tmp = Path(tempfile.mkdtemp(prefix="bench_eval_"))
        with torch_threads(1):
            info, _ = train_info_inv(system, preset="smoke", out=tmp / "stage1",
                                     progress=False)
            kkl = {v: train_observer(system, info, 1.0, 1.0, variant=v, preset="smoke",
                                     out=tmp / "stage2", progress=False)[0]
                   for v in VARIANTS}
    else:
        info = load_stage1(run)
        kkl = load_learned(run, system, VARIANTS)
    return {**kkl, "ekf": EKF(system), "pgain": PGain(system, info)}


def time_evaluation(threads, system, obs, kw, stacked):
    """Seconds and results of one call with every test (``stacked``) or one call per test."""
    with torch_threads(threads), timed() as t:
        if stacked:
            out = evaluate_observers(system, obs, TESTS, **kw)
        else:
            out = [evaluate_observers(system, obs, test, **kw) for test in TESTS]
    return t.seconds, out


def main(argv=None) -> None:
    ap = arguments(__doc__, seed=0)
    ap.add_argument("--system", default="vdp")
    ap.add_argument("--n-traj", type=int, nargs="+", default=[6, 100])
    add_run_argument(ap, help="a run directory: its kkl_opt_latent, kkl_contract and P̂⁻¹")
    a = ap.parse_args(argv)
    system = get_system(a.system)
    obs = observers_of(system, a.run)
    default = torch.get_num_threads()
    print(f"{a.system}: observers {list(obs)}; tests {TESTS}; torch default threads "
          f"{default}")
    print(f"{'n_traj':>6s} {'threads':>7s} {'stacked s':>10s} {'per test s':>11s} "
          f"{'per test / stacked':>19s} {'max rel diff RMSE':>18s}")
    for n in a.n_traj:
        kw = dict(n_traj=n, seed=a.seed, n_boot=200, progress=False)
        for threads in sorted({1, default}):
            t_st, st = time_evaluation(threads, system, obs, kw, stacked=True)
            t_pt, pt = time_evaluation(threads, system, obs, kw, stacked=False)
            diff = max(abs(st.block[t][o]["rmse"] - r.block[t][o]["rmse"])
                       / abs(r.block[t][o]["rmse"])
                       for t, r in zip(TESTS, pt) for o in obs)
            print(f"{n:6d} {threads:7d} {t_st:10.2f} {t_pt:11.2f} {t_pt / t_st:19.2f} "
                  f"{diff:18.1e}")


if __name__ == "__main__":
    main()
