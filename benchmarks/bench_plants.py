"""Beyond the paper's two plants: one table per catalogue plant from its run directory.

For each ``ROOT/<system>/`` written by ``kkl-casadi run <system> --out ROOT/<system>`` (or
run here when absent, with ``--preset``), prints

* stage 1: PDRE residual MSE (held-out samples), λ_min(P̂⁻¹), the relative error of P̂⁻¹ at a
  detectable equilibrium against its ARE solution, and an independent check along the
  plant's own trajectories: :func:`kkl_casadi.riccati.oracle.compare_by_forgetting` (scipy
  Riccati flow from two starts until both forget them, started ``--transient`` s after
  ``--oracle-points`` initial states of the init box, so on the attractor for a chaotic
  plant), median and worst relative Frobenius error;
* every observer's Test-M / Test-W RMSE (``f<k>``: over the non-diverged trajectories when
  k diverged), trajectories settled (|x̂ − x| < 0.5 until the end) and diverged;
* best learned KKL / EKF on Test M (``f<k>``: to the EKF over its non-diverged trajectories
  when it diverged on k, the rule of ``benchmarks/common.py``), ``kkl_opt*`` below
  ``kkl_contract``, the run's wall time;
* the conditioning of ``kkl_contract`` and ``kkl_opt_latent``: started on the manifold
  z₀ = T̂(x₀), the latent error and the state error at t = 15 s, and the median ‖∂τ̂/∂z‖
  along the true trajectories.

Run:  python benchmarks/bench_plants.py --root runs/plants [--systems quadtank rossler lorenz]
      [--preset quick] [--oracle-points 12] [--R 1]
"""

from __future__ import annotations

from pathlib import Path

from kkl_casadi.evaluation.plant import draw_initial_states
from kkl_casadi.job.pipeline import run
from kkl_casadi.riccati.oracle import compare_by_forgetting

from common import (LEARNED, TRANSIENT, arguments, best_over_yardstick, format_ratio,
                    load_learned, load_run, load_stage1, observer_rows)


def _g(v) -> str:
    return "—" if v is None else f"{v:.3g}"


def _table(name: str, out: Path, n_oracle: int, transient: float | None) -> None:
    r = load_run(out, need_metrics=True)
    m, system, Q, R = r.metrics, r.system, r.Q, r.R
    s1, ev = m["stage1"], m["evaluation"]
    info = load_stage1(out)
    x0, _ = draw_initial_states(system, n_oracle, 12345)
    tr = TRANSIENT.get(system.name, 0.0) if transient is None else transient
    orc = compare_by_forgetting(info, system, x0.numpy(), Q, R, T=30.0, transient=tr)
    eq = s1.get("equilibrium_are_rel_err")
    print(f"\n=== {system.name} (nx={system.nx}, ny={system.ny}, {m['preset']} preset, "
          f"seed {m['seed']}; wall time {m.get('total_seconds', float('nan')) / 60:.1f} min)")
    rel_traj = s1.get("pdre_residual_rel_traj")
    print(f"stage 1: PDRE residual MSE {s1['pdre_residual_mse']:.3g} (relative to ‖Q‖²: "
          f"{_g(s1.get('pdre_residual_rel'))} on the domain, {_g(rel_traj)} along "
          f"trajectories), λ_min(P̂⁻¹) "
          f"{s1['lambda_min_pinv']:.3g}, at the equilibrium vs ARE: "
          f"{'—' if eq is None else f'{eq:.2e}'}; along trajectories vs the forgetting oracle "
          f"({orc['n_scored']} of {orc['n']} points scored, transient {tr:g} s): median "
          f"{_g(orc['median_rel_err'])}, worst {_g(orc['max_rel_err'])} (largest gap between "
          f"the oracle's two flows {orc['max_spread']:.1e}; points above 1e-6 are not scored)")
    observer_rows(ev, list(ev["M"]))
    res = best_over_yardstick(ev, "M", LEARNED)
    note = " (yardstick over its non-diverged runs)" if res["yardstick_diverged"] else ""
    below = all(ev["M"][k]["rmse"] < ev["M"]["kkl_contract"]["rmse"]
                for k in ("kkl_opt", "kkl_opt_latent"))
    print(f"best learned: {res['best']}, Test M / yardstick ({res['yardstick']}) = "
          f"{format_ratio(res)}{note}; kkl_opt and "
          f"kkl_opt_latent below kkl_contract: {below}")


def _conditioning(system, out: Path, variant: str = "kkl_contract") -> None:
    """Why a KKL observer whose maps fit can still fail: start it on the manifold,
    z₀ = T̂(x₀), on 10 Test-N trajectories and compare the latent error |z − T̂(x)| with the
    state error |τ̂(z) − x| at t = 15 s, next to ‖∂τ̂/∂z‖ along the true trajectory."""
    import torch
    from torch.func import jacrev, vmap

    from kkl_casadi.evaluation.plant import noise_seed, simulate_plant
    obs = load_learned(out, system, [variant])[variant]
    x0, _ = draw_initial_states(system, 10, 0)
    run_ = simulate_plant(system, x0, "N", dt=0.01, horizon=30.0, seed=noise_seed(0, "N"))
    d = obs.dtype
    with torch.no_grad():
        z = obs.simulate_latent(run_.y.to(d), obs.model.T(x0.to(d)), 0.01)
        zt = obs.model.T(run_.x.to(d))
        k = 1500
        ez = float((z[:, k] - zt[:, k]).norm(dim=-1).median())
        ex = float((obs.model.tau(z[:, k]).double() - run_.x[:, k]).norm(dim=-1).median())
    pts = run_.x[:, 1500::50].reshape(-1, system.nx).to(d)
    J = vmap(jacrev(obs.model.tau))(obs.model.T(pts).detach())
    gain = float(torch.linalg.matrix_norm(J.detach(), ord=2).median())
    print(f"{variant} started on the manifold (10 Test-N trajectories, t = 15 s): median "
          f"|z − T̂(x)| {ez:.3g}, |x̂ − x| {ex:.3g}; median ‖∂τ̂/∂z‖ along x(t) {gain:.3g}")


def main(argv=None) -> int:
    ap = arguments(__doc__)
    ap.add_argument("--root", type=Path, default=Path("runs/plants"))
    ap.add_argument("--systems", nargs="+", default=["quadtank", "vdp_cubic", "rossler",
                                                        "lorenz"])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--oracle-points", type=int, default=12)
    ap.add_argument("--transient", type=float, default=None,
                    help="seconds before the oracle starts (default: per plant)")
    ap.add_argument("--R", type=float, default=None,
                    help="measurement weight of the runs made here (default: each plant's, "
                         "1 except lorenz 0.01)")
    a = ap.parse_args(argv)
    for name in a.systems:
        out = a.root / name
        if not (out / "metrics.json").is_file():
            run(name, preset=a.preset, R=a.R, out=out)
        _table(name, out, a.oracle_points, a.transient)
        system = load_run(out).system
        for variant in ("kkl_contract", "kkl_opt_latent"):
            _conditioning(system, out, variant)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
