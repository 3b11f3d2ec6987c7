"""Stage-1 benchmark: residual, λ_min, equilibrium error, interior error vs characteristics, time.

Run (one heavy job at a time on shared machines)::

    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage1.py --preset quick
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage1.py --preset quick --seeds 0 1 2
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage1.py --preset paper --from-pipeline

(``time_s`` is the training time recorded in the checkpoint, also when it was resumed.)

For VdP and reverse Duffing at R = 1 and R = 1e-2 (Q = I), plus 2- and 3-state linear plants
(where the exact P⁻¹ is the constant Kalman covariance S), it trains ``P̂⁻¹`` and prints

* ``res_rel`` = mean ‖ϱ‖_F² / ‖Q‖_F² (eq:P_residual) on held-out samples that neither trained
  nor selected the weights; ``val`` = the validation loss that selected them (the same mean
  plus the ARE term at detectable equilibria),
* ``lmin`` = λ_min(P̂⁻¹) over a 201×201 grid of the domain,
* ``eq_err`` = ‖P̂⁻¹(x_eq) − S‖_F / ‖S‖_F (``n/a`` where the linearization is not detectable),
* ``int_max`` = max relative Frobenius error against the characteristics oracle at interior
  points (VdP: inside the limit cycle; linear plants: against S on a grid of the domain),
* training seconds,
* for VdP and Duffing, where the residual sits (boundary strip, worst points, worst point).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

from kkl_casadi import systems
from kkl_casadi.riccati import compare_to_characteristics, pdre_residual, train_info_inv
from kkl_casadi.riccati.metrics import grid_points

from common import arguments, timed, write_json

VDP_POINTS = np.array([[0.5, 0.0], [0.0, 1.0], [-1.0, 0.5], [1.0, -1.0], [1.5, 0.5],
                       [0.2, 0.2], [-0.1, 0.05], [-1.5, -0.5]])


def _linear_err(model, sys_, Q, R, n=21):
    A0, C0 = sys_.linearize(np.zeros(sys_.nx))
    S = scipy.linalg.solve_continuous_are(A0.T, C0.T, Q, np.atleast_2d(R))
    lo, hi = sys_.domain
    axes = [np.linspace(a, b, n if sys_.nx == 2 else 9) for a, b in zip(lo, hi)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, sys_.nx)
    with torch.no_grad():
        P = model(torch.as_tensor(pts)).numpy()
    return float((np.linalg.norm(P - S, axis=(1, 2)) / np.linalg.norm(S)).max())


def _residual_away(model, sys_, Q, R, frac=0.2, n=20000):
    """mean ‖ϱ‖²/‖Q‖² over uniform samples outside the box of relative size ``frac`` about 0."""
    lo, hi = (np.asarray(b, float) for b in sys_.domain)
    x = np.random.default_rng(11).uniform(lo, hi, size=(n, sys_.nx))
    x = x[np.abs(x / (0.5 * (hi - lo))).max(1) > frac]
    r = pdre_residual(model, sys_.to_torch(), torch.as_tensor(x), Q, R)
    return float(r.detach().square().sum((-1, -2)).mean()) / float(np.sum(np.asarray(Q) ** 2))


def _residual_where(model, sys_, Q, R, n=201, strip=0.02, top=0.01):
    """Where the residual sits: on an ``n``-point grid per axis, the share of Σ‖ϱ‖² in the
    boundary strip of relative width ``strip`` (and that strip's share of the area), the share
    held by the ``top`` fraction of points with the largest residual, and the worst point."""
    lo, hi = (np.asarray(b, float) for b in sys_.domain)
    x = grid_points(lo, hi, n)
    with torch.no_grad():
        r = pdre_residual(model, sys_.to_torch(), torch.as_tensor(x), Q, R)
    r = r.square().sum((-1, -2)).numpy()
    u = (x - lo) / (hi - lo)
    in_strip = np.minimum(u, 1 - u).min(-1) < strip
    k = max(1, int(top * r.size))
    return {"n": n, "strip": strip, "strip_area": float(in_strip.mean()),
            "strip_share": float(r[in_strip].sum() / r.sum()), "top": top,
            "top_share": float(np.sort(r)[-k:].sum() / r.sum()),
            "argmax": x[int(r.argmax())].tolist(),
            "max_rel": float(r.max()) / float(np.sum(np.asarray(Q) ** 2))}


def main(argv=None):
    ap = arguments(__doc__, json_out=True)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--only", nargs="*", default=None,
                    help="subset of: vdp duffing lin2 lin3")
    ap.add_argument("--R", type=float, nargs="+", default=[1.0, 1e-2])
    ap.add_argument("--from-pipeline", action="store_true",
                    help="train into (or resume from) the stage-1 directories of "
                         "bench_pipeline.py's runs/bench_<system>_<preset> (R = 1: stage1/, "
                         "R = 1e-2: compare_R/stage1/), so that one training serves both "
                         "benchmarks (same preset and seed: the same numbers)")
    ap.add_argument("--set", default=None, metavar="JSON",
                    help='stage-1 options over the preset, e.g. '
                         '\'{"sup_weight": 0, "res_norm": 0}\'')
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    overrides = json.loads(args.set) if args.set else None
    cases = {
        "vdp": systems.van_der_pol(),
        "duffing": systems.reverse_duffing(),
        "lin2": systems.linear(np.array([[0.3, 1.0], [-1.0, 0.2]]), np.array([[1.0, 0.0]]),
                               domain=([-2.0, -2.0], [2.0, 2.0])),
        "lin3": systems.linear(np.array([[0.1, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, 0.2]]),
                               np.array([[1.0, 0.0, 0.0]])),
    }
    rows = []
    print(f"{'system':8s} {'R':>6s} {'seed':>4s} {'res_rel':>9s} {'val':>9s} {'lmin':>9s} "
          f"{'eq_err':>9s} "
          f"{'int_max':>9s} {'time_s':>7s}")
    for name, sys_ in cases.items():
        if args.only and name not in args.only:
            continue
        Rs = args.R if name in ("vdp", "duffing") else [args.R[0]]
        for R in Rs:
            Q = np.eye(sys_.nx)
            for seed in args.seeds:
                out = None
                if args.from_pipeline and name in ("vdp", "duffing") and seed == 0 \
                        and overrides is None and R in (1.0, 1e-2):
                    run = Path("runs") / f"bench_{name}_{args.preset}"
                    out = run / ("stage1" if R == 1.0 else "compare_R/stage1")
                with timed() as clock:
                    model, met = train_info_inv(sys_, Q, R, preset=args.preset, seed=seed,
                                                progress=False, options=overrides, out=out)
                wall = clock.seconds
                if name == "vdp":
                    cmp = compare_to_characteristics(model, sys_, VDP_POINTS, Q, R)
                    interior = cmp["max_rel_err"]
                elif name.startswith("lin"):
                    interior = _linear_err(model, sys_, Q, R)
                else:
                    interior = None
                eq = met["equilibrium_are_rel_err"]
                row = {"system": name, "R": R, "seed": seed, "preset": args.preset,
                       "pdre_residual_rel": met["pdre_residual_rel"],
                       "best_val_loss": met["best_val_loss"],
                       "lambda_min_pinv": met["lambda_min_pinv"],
                       "equilibrium_are_rel_err": eq, "interior_max_rel_err": interior,
                       "train_seconds": met["train_seconds"], "wall_seconds": wall,
                       "epochs_run": met["epochs_run"], "overrides": overrides}
                if name == "duffing":
                    rec = met["equilibria"][0]
                    row["pinv_eigs_at_0"] = rec["pinv_eigs_at_eq"]
                    row["near_0"] = rec["near_box_0.05"]
                    row["res_rel_away_from_0"] = _residual_away(model, sys_, Q, R)
                if name in ("vdp", "duffing"):
                    row["where"] = _residual_where(model, sys_, Q, R)
                rows.append(row)
                print(f"{name:8s} {R:6.0e} {seed:4d} {met['pdre_residual_rel']:9.2e} "
                      f"{met['best_val_loss']:9.2e} "
                      f"{met['lambda_min_pinv']:9.2e} "
                      f"{'n/a' if eq is None else format(eq, '9.2e'):>9s} "
                      f"{'n/a' if interior is None else format(interior, '9.2e'):>9s} "
                      f"{met['train_seconds']:7.1f}", flush=True)
                if name == "duffing":
                    print(f"{'':8s} P_inv(0) eigenvalues {np.round(rec['pinv_eigs_at_eq'], 3)}; "
                          f"near 0 (box 5%): lambda_max {row['near_0']['lambda_max_pinv']:.3g}, "
                          f"residual {row['near_0']['residual_mse']:.3g}; res_rel outside the "
                          f"20% box {row['res_rel_away_from_0']:.2e}; relative residual at 0 "
                          f"{rec['residual_rel_at_eq']:.3g} against the floor "
                          f"{rec['are_residual_floor']:.3g} of every P_inv (no ARE solution)",
                          flush=True)
                if "where" in row:
                    w = row["where"]
                    print(f"{'':8s} residual on a {w['n']}-point grid: "
                          f"{w['strip_share']:.0%} in the {w['strip']:.0%} boundary strip "
                          f"({w['strip_area']:.0%} of the area), "
                          f"{w['top_share']:.0%} in the worst {w['top']:.0%} of points; max "
                          f"{w['max_rel']:.3g} at {np.round(w['argmax'], 3)}", flush=True)
    write_json(args.json, rows)


if __name__ == "__main__":
    main()
