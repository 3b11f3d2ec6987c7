"""The evaluation's rollouts in torch against their compiled form (old against new).

Run::

    python benchmarks/bench_rollout.py [--systems vdp forced_vdp lorenz quadtank vdp_chain4]
                                       [--n-traj 6 100] [--run DIR]

For each plant, :func:`~kkl_casadi.evaluation.metrics.evaluate_observers` runs the observers
of a run on Test M, W and N stacked (as the job does), once with every rollout in torch and
once with :func:`~kkl_casadi.torch_to_casadi.rollout.compile_observers`' observers (the KKL
observers, ``ekf``, ``ukf`` and ``ekf_ct`` as compiled C steps; ``pgain`` in torch either
way).  It prints, per observer, the rollout's seconds for the three tests
(``sim_seconds`` × 3) both ways, their ratio and the largest relative difference of its
RMSEs over the tests; then the seconds of the whole ``evaluate_observers`` call (the plant
simulations included) both ways, and the compilation's.

The observers: those of a finished run (``--run``, one plant), or, by default, untrained
networks of the quick preset's architecture in its float32 (stage 2: ``hidden`` 32, 2 layers,
``nq`` 16; P̂⁻¹: (64, 64, 64)), with the plant's Q, R — a rollout's cost depends on the
architecture, not on the weights, while the RMSEs of untrained observers mean nothing beyond
the comparison of the two engines (for a float32 model the relative differences are float32
rounding: the compiled step integrates the latent state in float64).  One torch thread
(``--threads``), as the job evaluates.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from kkl_casadi.evaluation.metrics import evaluate_observers
from kkl_casadi.kkl.model import Cast, KKLObserver, build_model
from kkl_casadi.options.stage2 import resolve_stage2_options
from kkl_casadi.riccati import InfoInvNet
from kkl_casadi.systems import get_system
from kkl_casadi.torch_to_casadi import rollout as rollout_mod
from kkl_casadi.torch_to_casadi.rollout import compile_observers
from kkl_casadi.weights import plant_weights

from common import (TESTS, add_run_argument, arguments, baselines, load_learned, load_stage1,
                    pin_threads)

#: (variant name, latent dynamics) of the untrained observers
VARIANTS = (("kkl_opt_latent", "noderen"), ("kkl_contract", "noderen"),
            ("kkl_heuristic", "linear"))


def untrained(system, seed: int) -> dict:
    """KKL observers and a P̂⁻¹ network of the quick architecture, random weights."""
    cfg = resolve_stage2_options("quick")
    g = torch.Generator().manual_seed(seed)
    box = getattr(system, "input_domain", None) if system.nu else None
    kkl = {name: KKLObserver(build_model(system.nx, system.ny, system.domain, cfg, latent, g,
                                         input_domain=box), name, system=system)
           for name, latent in VARIANTS}
    torch.manual_seed(seed)
    lo, hi = (np.asarray(b, float) for b in system.domain)
    if system.nu:                   # P̂⁻¹(x, u) on the joint box, as stage 1 builds it
        lo = np.concatenate([lo, np.asarray(box[0], float)])
        hi = np.concatenate([hi, np.asarray(box[1], float)])
    info = InfoInvNet(system.nx, (lo, hi), hidden=(64, 64, 64),
                      n_in=system.nx + system.nu if system.nu else None).float()
    return {"kkl": kkl, "info": Cast(info)}     # called in float32, as a loaded float32 P̂⁻¹


def observers_of(system, run: Path | None, seed: int) -> dict:
    if run is not None:
        kkl = load_learned(run, system)
        info = load_stage1(run)
    else:
        parts = untrained(system, seed)
        kkl, info = parts["kkl"], parts["info"]
    Q, R = plant_weights(system)
    return {**kkl, **baselines(system, info, Q, R)}


def one(system, observers, n: int, seed: int) -> tuple[float, dict]:
    t0 = time.perf_counter()
    ev = evaluate_observers(system, observers, TESTS, n_traj=n, seed=seed, n_boot=1,
                            progress=False, keep_trajectories=False)
    return time.perf_counter() - t0, ev.block


def main(argv=None) -> None:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--systems", nargs="+",
                    default=["vdp", "forced_vdp", "lorenz", "quadtank", "vdp_chain4"])
    ap.add_argument("--n-traj", type=int, nargs="+", default=[6, 100])
    add_run_argument(ap, help="a run directory (one plant): its observers instead of the "
                              "untrained ones")
    a = ap.parse_args(argv)
    pin_threads(a.threads)
    if a.run is not None and len(a.systems) != 1:
        ap.error("--run takes one plant in --systems: the run's")
    for name in a.systems:
        system = get_system(name)
        obs = observers_of(system, a.run, a.seed)
        rollout_mod._STEPS.clear()                 # every plant pays its own compilation
        t0 = time.perf_counter()
        fast, engine = compile_observers(obs)
        t_compile = time.perf_counter() - t0
        done = [n for n, e in engine.items() if e == "casadi"]
        print(f"\n{name} (nx = {system.nx}): compiled {done} in {t_compile:.2f} s")
        for n in a.n_traj:
            t_old, old = one(system, obs, n, a.seed)
            t_new, new = one(system, fast, n, a.seed)
            print(f"  {n} trajectories per test, {TESTS} stacked; seconds of the rollouts")
            print(f"  {'observer':18s} {'engine':7s} {'torch':>8s} {'compiled':>9s} "
                  f"{'ratio':>6s} {'max rel diff RMSE':>18s}")
            for o in obs:
                so = 3 * old["M"][o]["sim_seconds"]
                sn = 3 * new["M"][o]["sim_seconds"]
                diffs = [abs(new[t][o]["rmse"] - old[t][o]["rmse"]) / abs(old[t][o]["rmse"])
                         for t in TESTS if np.isfinite(old[t][o]["rmse"])
                         and old[t][o]["rmse"] > 0]
                d = f"{max(diffs):.1e}" if diffs else "-"
                print(f"  {o:18s} {engine[o]:7s} {so:8.2f} {sn:9.2f} {so / sn:6.1f} "
                      f"{d:>18s}")
            print(f"  evaluate_observers: torch {t_old:.2f} s, compiled {t_new:.2f} s "
                  f"(ratio {t_old / t_new:.2f}), plus {t_compile:.2f} s of compilation")


if __name__ == "__main__":
    main()
