"""Why the stage-1 Riccati targets of a plant are valid or not.

A historical study (see ``README.md`` here), kept runnable.

Run::

    python benchmarks/experiments/bench_targets.py --systems quadtank lorenz rossler vdp [--n 2000]

A Riccati target (:func:`kkl_casadi.riccati.targets.riccati_targets`) integrates the plant
backward from a sample for up to ``sup_T`` seconds while it stays in the domain, then the
Riccati flow forward from two starts; it is kept where the two agree to ``sup_tol`` (the flow
has forgotten its start) or where the backward run reached a detectable equilibrium.  For
each plant this prints, on ``--n`` samples from stage 1's distribution (uniform in the
domain, the plant's ``traj_fraction`` of them along trajectories; its default Q, R; the
preset's ``sup_T``, ``sup_dt``, ``sup_tol``; both starts scaled from the first detectable
equilibrium's S, as in stage 1):

* how many are valid, and how many from an equilibrium,
* quantiles of the backward time spent in the domain (``elapsed``) and of the relative gap
  between the two starts (``spread``),
* at each detectable equilibrium, the slowest filter pole ``λ = min |Re eig(A − S CᵀR⁻¹C)|``
  and the time the linearised flow needs to shrink the starts' initial gap (0.75) to
  ``sup_tol``: ``t_forget = ln(0.75 / sup_tol) / (2λ)`` (the gap ΔΠ obeys
  ``ΔΠ' = A_cl ΔΠ + ΔΠ A_clᵀ`` to first order).

A plant whose backward trajectories leave the domain sooner than ``t_forget`` has few valid
targets; stage 1 is then fitted by its PDE residual alone.  Nothing is timed.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # benchmarks/common.py

from kkl_casadi import systems  # noqa: E402
from kkl_casadi.options import STAGE1_PRESETS, resolve_stage1_options  # noqa: E402
from kkl_casadi.riccati.targets import riccati_targets  # noqa: E402
from kkl_casadi.riccati.view import stage1_view  # noqa: E402
from kkl_casadi.sampling import replace_by_trajectories, uniform_points  # noqa: E402
from kkl_casadi.seeding import generator  # noqa: E402
from kkl_casadi.weights import plant_weights  # noqa: E402

from common import arguments, pin_threads  # noqa: E402


def report(name: str, n: int, preset: str, seed: int) -> None:
    sysm = systems.get_system(name)
    cfg = resolve_stage1_options(preset, sysm.stage1_options)  # the plant's options
    Qn, Rn = plant_weights(sysm)
    st = sysm.to_torch()
    g = generator(seed)
    xs = uniform_points(n, sysm.domain, g)
    if cfg["traj_fraction"] > 0:
        replace_by_trajectories(sysm, xs, cfg["traj_fraction"], cfg["traj_horizon"], g,
                                speed_share=cfg["traj_speed"])
    eqs = [e for e in stage1_view(sysm).equilibria(Qn, Rn) if e.S is not None]
    tg = riccati_targets(st, xs, Qn, Rn, domain=sysm.domain,
                         equilibria=[(e.x, e.S) for e in eqs],
                         T=cfg["sup_T"], dt=cfg["sup_dt"], tol=cfg["sup_tol"])
    q = (0.1, 0.5, 0.9, 1.0)
    el = np.quantile(tg["elapsed"].numpy(), q)
    sp = np.quantile(tg["spread"].numpy(), q)
    print(f"[targets] {name}: {int(tg['valid'].sum())} of {n} valid "
          f"({int((tg['valid'] & tg['from_eq']).sum())} from an equilibrium); sup_T "
          f"{cfg['sup_T']:g}, sup_tol {cfg['sup_tol']:g}, traj_fraction "
          f"{cfg['traj_fraction']:g}")
    print(f"[targets] {name}: elapsed (backward time in the domain) q10/50/90/max "
          + " / ".join(f"{v:.2f}" for v in el))
    print(f"[targets] {name}: spread (gap of the two starts) q10/50/90/max "
          + " / ".join(f"{v:.3g}" for v in sp))
    for e in eqs:
        A, C = sysm.linearize(e.x)
        Acl = A - e.S @ C.T @ np.linalg.solve(Rn, C)
        lam = float(np.min(np.abs(np.linalg.eigvals(Acl).real)))
        t_forget = math.log(0.75 / cfg["sup_tol"]) / (2.0 * lam)
        print(f"[targets] {name}: equilibrium {np.round(e.x, 3).tolist()}: slowest filter "
              f"pole {lam:.3f} /s, t_forget {t_forget:.2f} s")
    if not eqs:
        print(f"[targets] {name}: no detectable equilibrium")


def main() -> None:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--systems", nargs="+", default=["quadtank", "lorenz", "rossler", "vdp"])
    ap.add_argument("--n", type=int, default=2000, help="samples per plant")
    ap.add_argument("--preset", default="quick", choices=sorted(STAGE1_PRESETS))
    args = ap.parse_args()
    pin_threads(args.threads)
    for name in args.systems:
        report(name, args.n, args.preset, args.seed)


if __name__ == "__main__":
    main()
