"""Test N (no noise) of every observer at dt = 0.01, 0.005, 0.0025: the hold's lag, before and
after the sample alignment of protocol version 2.

Without noise an observer's error after its transient is its own bias.  Under the 0.1 scheme
a continuous-time observer integrated [t_k, t_{k+1}] with y_k held, and its estimate at t_k
used y_0 … y_{k-1}: a one-sample lag whose error halves with dt.  Under version 2 the step is
taken once y_{k+1} has arrived, y linear between the two samples
(:func:`kkl_casadi.integrate.rollout_sampled`), and the sampled-data filters report
x̂_{k|k}.  For every observer with a vector field (``ekf_ct``, ``pgain``, the learned KKL
variants of ``--run``) this prints the Test-N RMSE of both schemes side by side, on the same
plant trajectories (the protocol's, its plant in substeps); the sampled-data ``ekf`` and
``ukf`` are printed in the version-2 alignment (the 0.1 one scored their prediction
x̂_{k|k-1}).

Run:  python benchmarks/bench_alignment.py [--run RUN_DIR] [--n-traj 100]
      (without --run: the filters on ``--system`` alone, default vdp)
"""

from __future__ import annotations

import torch

from common import add_run_argument, arguments, load_learned, load_run, load_stage1, pin_threads

from kkl_casadi.evaluation.baselines import EKF, UKF, EKFContinuous, PGain
from kkl_casadi.evaluation.metrics import rmse
from kkl_casadi.evaluation.plant import draw_initial_states, noise_seed, simulate_plant
from kkl_casadi.integrate import rk4_step
from kkl_casadi.systems import get_system
from kkl_casadi.weights import plant_weights

DTS = (0.01, 0.005, 0.0025)


def held(rhs, x0, y, dt):
    """The 0.1 scheme: RK4 on [t_k, t_{k+1}] with y_k held; x̂(t_k) from y_0 … y_{k-1}
    (``y`` has the N samples; the estimates at the N sample times)."""
    xs = [x0]
    x = x0
    for k in range(y.shape[1] - 1):
        x = rk4_step(rhs, x, y[:, k], dt)
        xs.append(x)
    return torch.stack(xs, 1)


def vector_fields(system, obs: dict, R):
    """``{name: (rhs(x, y), to_x, from_x)}``: each continuous-time observer as an ODE on its own
    state, with the map back to x̂ and from x̂₀ (identity, or τ̂ / T̂ of a KKL observer)."""
    out = {}
    m = system.to_torch()
    if "ekf_ct" in obs:
        e = obs["ekf_ct"]
        nx = system.nx
        Q = torch.as_tensor(e.Q)
        Ri = torch.as_tensor(e.R_inv)

        def rhs_ekf(s, y):
            x, S = s[:, :nx], s[:, nx:].reshape(-1, nx, nx)
            dx, dS = e.rhs(x, S, y, Q, Ri)
            return torch.cat([dx, dS.reshape(-1, nx * nx)], 1)

        out["ekf_ct"] = (rhs_ekf, lambda s: s[..., :nx],
                         lambda x: torch.cat([x, torch.eye(nx, dtype=x.dtype).reshape(1, -1)
                                              .expand(x.shape[0], -1)], 1))
    if "pgain" in obs:
        pg = obs["pgain"]
        Ri = torch.as_tensor(pg.R_inv)

        def rhs_pg(x, y):
            innov = (Ri @ (y - m.h(x)).unsqueeze(-1))
            return m.f(x) + (pg.info_inv(x) @ (m.C(x).transpose(-1, -2) @ innov)).squeeze(-1)

        out["pgain"] = (rhs_pg, lambda x: x, lambda x: x)
    for name, o in obs.items():
        if not name.startswith("kkl_"):
            continue
        mats, phi = o.model.phi.matrices(), o.model.phi
        out[name] = ((lambda z, y, mats=mats, phi=phi: phi.apply(mats, z, y)),
                     (lambda z, o=o: o.model.tau(z)), (lambda x, o=o: o.model.T(x)))
    return out


def main() -> None:
    ap = arguments(__doc__, threads=1)
    add_run_argument(ap)
    ap.add_argument("--system", default="vdp", help="plant without --run")
    ap.add_argument("--n-traj", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="protocol seed of the trajectories")
    args = ap.parse_args()
    pin_threads(args.threads)
    if args.run is not None:
        run = load_run(args.run)
        system, Q, R = run.system, run.Q, run.R
        obs = {"pgain": PGain(system, load_stage1(args.run).double(), R)}
        obs.update({n: o for n, o in load_learned(args.run, system).items()})
    else:
        system = get_system(args.system)
        Q, R = plant_weights(system, None, None)
        obs = {}
    obs.update({"ekf": EKF(system, Q, R), "ukf": UKF(system, Q, R),
                "ekf_ct": EKFContinuous(system, Q, R)})
    fields = vector_fields(system, obs, R)
    x0, xh0 = draw_initial_states(system, args.n_traj, args.seed)
    table = {}
    for dt in DTS:
        plant = simulate_plant(system, x0, "N", dt=dt, horizon=30.0,
                               seed=noise_seed(args.seed, "N"))
        for name, o in obs.items():
            with torch.no_grad():
                new = o.simulate(plant.y, xh0, dt).double()
                old = None
                if name in fields:
                    rhs, to_x, from_x = fields[name]
                    d = getattr(o, "dtype", torch.float64)
                    s0 = from_x(xh0.to(d))
                    old = to_x(held(rhs, s0, plant.y.to(d), dt)).double()
            table.setdefault(name, {})[dt] = (
                None if old is None else rmse(plant.x, old, plant.t),
                rmse(plant.x, new, plant.t))
    head = "".join(f"  dt={dt:<7g} 0.1 → 2    " for dt in DTS)
    print(f"{system.name}: Test N RMSE over t in [15, 30] s, {args.n_traj} trajectories, "
          f"protocol seed {args.seed}; 0.1 = y held (one-sample lag), 2 = y linear / x̂_(k|k)")
    print(f"{'observer':16s}{head}")
    for name, row in table.items():
        cells = "".join(("      —    " if a is None else f"  {a:9.2e}") + f" → {b:9.2e}"
                        for a, b in (row[dt] for dt in DTS))
        print(f"{name:16s}{cells}")


if __name__ == "__main__":
    main()
