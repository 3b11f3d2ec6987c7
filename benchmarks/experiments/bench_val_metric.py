"""Stage 1: which validation loss picks the weights (``val_metric``), on a plant of the catalogue.

A historical study (see ``README.md`` here), kept runnable.  For each ``--metrics`` value,
trains ``P̂⁻¹`` (``kkl_casadi.riccati.train_info_inv``, the plant's own stage-1 options,
``--preset``, ``--seed``) into ``ROOT/<metric>/<system>/stage1`` (an
existing finished training there is reused) and prints, side by side:

* the epoch whose weights were kept and the epochs run,
* the PDRE residual mean ‖ϱ‖²/‖Q‖² on held-out samples of the training distribution and
  along trajectories, its maximum, λ_min(P̂⁻¹) on the grid,
* the independent check along the plant's trajectories: the relative Frobenius error of P̂⁻¹
  against :func:`kkl_casadi.riccati.oracle.compare_by_forgetting` (the scipy Riccati flow
  from two starts until both forget them) at ``--oracle-points`` states reached after
  ``--transient`` s from the init box, median and worst.

The stage-2 observer trained on each of these networks is scored on validation trajectories
by ``benchmarks/experiments/bench_stage2_screens.py polish --stage1 'ROOT/<metric>/{system}'``.

Run:  python benchmarks/experiments/bench_val_metric.py --root runs/val_metric [--system rossler]
      [--metrics plain relative] [--preset quick] [--seed 0]
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # benchmarks/common.py

from kkl_casadi.evaluation.plant import draw_initial_states  # noqa: E402
from kkl_casadi.riccati import load_info_inv, train_info_inv  # noqa: E402
from kkl_casadi.riccati.oracle import compare_by_forgetting  # noqa: E402
from kkl_casadi.systems import get_system  # noqa: E402
from kkl_casadi.weights import plant_weights  # noqa: E402

from common import TRANSIENT, arguments, pin_threads  # noqa: E402


def main(argv=None) -> int:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--root", default="runs/val_metric")
    ap.add_argument("--system", default="rossler")
    ap.add_argument("--metrics", nargs="+", default=["plain", "relative"])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--oracle-points", type=int, default=12)
    ap.add_argument("--transient", type=float, default=None,
                    help="seconds before the oracle starts (default: per plant)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S")
    pin_threads(args.threads)
    system = get_system(args.system)
    Q, R = plant_weights(system)
    x0, _ = draw_initial_states(system, args.oracle_points, 12345)
    tr = TRANSIENT.get(system.name, 0.0) if args.transient is None else args.transient
    rows = []
    for metric in args.metrics:
        out = Path(args.root) / metric / system.name / "stage1"
        _, m = train_info_inv(system, Q, R, preset=args.preset, seed=args.seed, out=out,
                              options={"val_metric": metric}, progress=False)
        info = load_info_inv(out)
        orc = compare_by_forgetting(info, system, x0.numpy(), Q, R, T=30.0, transient=tr)
        rows.append((metric, m, orc))
    print(f"\n=== {system.name}, stage 1 {args.preset} preset, seed {args.seed}; oracle at "
          f"{args.oracle_points} states after {tr:g} s")
    print(f"{'val_metric':11s} {'best/run':>9s} {'res dom':>9s} {'res traj':>9s} "
          f"{'res max':>9s} {'λ_min':>9s} {'oracle med':>10s} {'worst':>7s} {'scored':>7s} "
          f"{'train s':>8s}")
    for metric, m, orc in rows:
        print(f"{metric:11s} {m['best_epoch']:>4d}/{m['epochs_run']:<4d} "
              f"{m['pdre_residual_rel']:9.3g} {m.get('pdre_residual_rel_traj', float('nan')):9.3g} "
              f"{m['pdre_residual_max']:9.3g} {m['lambda_min_pinv']:9.2e} "
              f"{orc['median_rel_err']:10.3f} {orc['max_rel_err']:7.3f} "
              f"{orc['n_scored']:>3d}/{orc['n']:<3d} {m['train_seconds']:8.0f}")
    print(json.dumps({metric: {"best_epoch": m["best_epoch"], "oracle_median":
                               orc["median_rel_err"]} for metric, m, orc in rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
