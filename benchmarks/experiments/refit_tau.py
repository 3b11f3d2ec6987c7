"""Issue 41's diagnostic: is the pointwise PDE misfit what holds a learned observer back?

Freeze a trained observer's latent dynamics φ̂ and its T̂, run φ̂ on noise-free simulated
measurements from z₀ = T̂(x₀) (the true initial state: the latent trajectory starts on the
learned manifold), and refit τ̂ by least squares on the pairs (z(t), x(t)) of those latent
trajectories (after a burn-in, from the trained τ̂).  If the refitted observer is much more
accurate, the latent state carries the information and the maps trained on the pointwise
PDE loss are what is off along the orbits (the latent error obeys
ė = φ̂(z, y) − φ̂(T̂(x), y) − r_pde(x(t)), which ℓ_pde sees only pointwise); if it is not,
φ̂ itself loses the information.

Training pairs: ``--n-traj`` trajectories from the initial box (the plant's protocol dt and
horizon), a seed of their own.  Scored on validation trajectories (Test N and Test M of the
plant's protocol, the run's validation seed, never its test seed) and, for the Qube plants,
on the eight recordings (α RMSE modulo 2π from the first time + 2 s, through
:func:`kkl_casadi.estimate`).  A refitted τ̂ is a diagnostic, never a reported observer.

Run:  python benchmarks/experiments/refit_tau.py --run RUN_DIR [--variant NAME]
      [--n-traj 200] [--iters 3000] [--json PATH]
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import (arguments, load_run, pin_threads, qube_alpha_rmse, timed,  # noqa: E402
                    write_json)

from kkl_casadi.evaluation.metrics import evaluate_observers  # noqa: E402
from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant  # noqa: E402
from kkl_casadi.evaluation.plant import validation_seed  # noqa: E402
from kkl_casadi.evaluation.protocol import Protocol  # noqa: E402
from kkl_casadi.kkl import load_observer  # noqa: E402
from kkl_casadi.kkl.checkpoint import observer_path  # noqa: E402

PAIR_SEED = 4141          # the training pairs' own seed (initial states and nothing else)


def latent_pairs(system, obs, n_traj: int, burn: float):
    p = Protocol.from_dict(system.protocol or {})
    x0, _ = draw_initial_states(system, n_traj, seed=PAIR_SEED)
    plant = simulate_plant(system, x0, "N", dt=p.dt, horizon=p.horizon, seed=PAIR_SEED,
                           substeps=p.plant_substeps)
    with torch.no_grad():
        z0 = obs.model.T(x0.to(obs.dtype))
        z = obs.simulate_latent(plant.y.to(obs.dtype), z0, p.dt)
    keep = plant.t >= burn
    inside = ~plant.left_domain
    X = plant.x[inside][:, keep].reshape(-1, system.nx).to(obs.dtype)
    Z = z[inside][:, keep].reshape(-1, obs.nz)
    return X, Z, int(inside.sum())


def refit(obs, X, Z, iters: int, seed: int):
    new = copy.deepcopy(obs)
    tau = new.model.tau
    scale = X.std(0).clamp_min(1e-6)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(tau.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        idx = torch.randint(0, X.shape[0], (512,), generator=gen)
        loss = (((tau(Z[idx]) - X[idx]) / scale) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        before = float((((obs.model.tau(Z) - X) / scale) ** 2).mean())
        after = float((((tau(Z) - X) / scale) ** 2).mean())
    return new, before, after


def main():
    ap = arguments(__doc__, json_out=True)
    ap.add_argument("--run", required=True, type=Path)
    ap.add_argument("--variant", default=None,
                    help="default: the run's choice on validation (metrics.json)")
    ap.add_argument("--n-traj", type=int, default=200)
    ap.add_argument("--iters", type=int, default=3000)
    ap.add_argument("--burn", type=float, default=2.0)
    args = ap.parse_args()
    pin_threads(1)
    run = load_run(args.run, need_metrics=True)
    system = run.system
    variant = args.variant or run.metrics["evaluation"]["selection"]["chosen"]
    obs = load_observer(observer_path(args.run / "stage2", variant), system)
    with timed() as clock:
        X, Z, n_in = latent_pairs(system, obs, args.n_traj, args.burn)
        new, before, after = refit(obs, X, Z, args.iters, seed=PAIR_SEED)
    print(f"{system.name} {variant}: {X.shape[0]} pairs from {n_in} of {args.n_traj} "
          f"trajectories that stayed in the domain; scaled mean square of τ̂(z) − x on them: "
          f"{before:.4g} trained, {after:.4g} refitted ({clock.seconds:.0f} s)")
    observers = {variant: obs, f"{variant}_refit": new}
    ev = evaluate_observers(system, observers, ("N", "M"), seed=validation_seed(run.seed),
                            n_traj=100, progress=False, keep_trajectories=False, n_boot=1)
    out = {"variant": variant, "pairs": int(X.shape[0]), "fit_before": before,
           "fit_after": after, "validation": {}}
    for test in ("N", "M"):
        r = {n: ev.block[test][n]["rmse"] for n in observers}
        out["validation"][test] = r
        print(f"  validation Test {test}: " + ", ".join(f"{n} {v:.4f}" for n, v in r.items()))
    if system.name in ("qube_servo2", "qube_servo2_theta"):
        rows = qube_alpha_rmse(system, observers)
        out["recordings"] = rows
        for n in observers:
            vals = [rows[i][n] for i in rows]
            fin = [v for v in vals if v is not None]
            print(f"  recordings 1-8, α RMSE {n}: " + " ".join(
                "  div " if v is None else f"{v:.3f}" for v in vals)
                + (f"   median {np.median(fin):.3f}" if fin else ""))
    write_json(args.json, out)


if __name__ == "__main__":
    main()
