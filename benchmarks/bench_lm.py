"""Stage-1 Levenberg–Marquardt: the dense Gram system (Cholesky) against matrix-free CG.

Run (one heavy job at a time)::

    python benchmarks/bench_lm.py cost [--systems vdp lorenz quadtank vdp_chain3 vdp_chain4]
    python benchmarks/bench_lm.py accuracy [--systems vdp duffing] [--seed 0]
                                           [--solvers cholesky cg] [--cg-iters N]

``cost``: per plant, three stage-1 trainings on the paper preset's LM settings with a short
Adam phase (``--epochs``, 20 000 samples, 500 Riccati targets) from the same seed — without a
polish, then ``--steps`` LM steps with ``lm_solver="cholesky"`` (the Gram rows capped by
``lm_max_rows``, 10 500) and with ``"cg"`` (every sample of ``lm_rows``, ``lm_sup_rows``; no
cap) — and prints the seconds per LM step (the training's time minus the unpolished one's,
over the steps; the unpolished one timed twice, its faster time kept), the rows of one step,
the CG iterations per step and the validation loss after the steps.  The growth of a step's
cost with the rows is the point: the Gram product grows with their square and its factor with
their cube, CG with the rows.

``accuracy``: the full paper preset of stage 1 (R = 1, Q = I) with each solver, same seed, and
the held-out relative PDRE residual (``pdre_residual_rel``, also along trajectories), the error
at the equilibrium, the training time, and the largest relative error against the forgetting
oracle (:func:`~kkl_casadi.riccati.oracle.compare_by_forgetting`, scipy, on 12 points of the
initial box followed along the plant) — the target: CG no worse than 1.1× the dense residual.
``--solvers`` picks the trainings, ``--cg-iters`` the CG training's ``lm_cg_iters`` (its row
then reads ``cg/N``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from kkl_casadi.evaluation.plant import draw_initial_states
from kkl_casadi.riccati import train_info_inv
from kkl_casadi.riccati.oracle import compare_by_forgetting
from kkl_casadi.systems import get_system

from common import arguments, pin_threads, timed

SOLVERS = ("cholesky", "cg")


def _train(system, tmp: Path, tag: str, options: dict, seed: int):
    """Stage 1 on the paper preset with ``options``, Q = I, R = 1; and its wall time."""
    with timed() as t:
        res = train_info_inv(system, 1.0, 1.0, preset="paper", seed=seed, out=tmp / tag,
                             progress=False, resume=False, options=options)
    return res, t.seconds


def cost(args) -> None:
    print(f"{'plant':<12} {'nx':>3} | {'solver':<8} {'rows/step':>9} {'s/step':>7} "
          f"{'CG it/step':>10} {'val loss':>10}")
    for name in args.systems:
        s = get_system(name)
        base = dict(epochs=args.epochs, n_train=20_000, n_val=5_000, polish_n=20_000,
                    sup_n=500, patience=args.epochs + 1)
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            # the unpolished training twice: the first call of a process pays one-time costs
            t_adam = min(_train(s, tmp, f"adam{k}", dict(base, polish_iters=0), args.seed)[1]
                         for k in range(2))
            m = s.nx * (s.nx + 1) // 2
            for solver in SOLVERS:
                opts = dict(base, polish_iters=args.steps, polish_chunk=args.steps,
                            lm_solver=solver)
                res, t = _train(s, tmp, solver, opts, args.seed)
                n_res, n_sup = res.metrics["lm_step_samples"]
                rows = (n_res + n_sup) * m
                it = res.metrics["lm_cg_products"] / args.steps
                print(f"{name:<12} {s.nx:>3} | {solver:<8} {rows:>9d} "
                      f"{(t - t_adam) / args.steps:>7.2f} "
                      f"{it if solver == 'cg' else float('nan'):>10.1f} "
                      f"{res.metrics['best_val_loss']:>10.3e}", flush=True)


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def accuracy(args) -> None:
    print(f"{'plant':<10} {'solver':<8} {'res_rel':>9} {'res_traj':>9} {'eq_err':>9} "
          f"{'oracle med':>10} {'oracle max':>10} {'train s':>8}")
    for name in args.systems:
        s = get_system(name)
        x0, _ = draw_initial_states(s, 12, 12345)
        with tempfile.TemporaryDirectory() as tmp:
            for solver in args.solvers:
                opts, label = {"lm_solver": solver}, solver
                if solver == "cg" and args.cg_iters is not None:
                    opts["lm_cg_iters"] = args.cg_iters
                    label = f"cg/{args.cg_iters}"
                res, t = _train(s, Path(tmp), solver, opts, args.seed)
                m = res.metrics
                orc = compare_by_forgetting(res.info_inv, s, x0.numpy(), 1.0, 1.0, T=30.0)
                print(f"{name:<10} {label:<8} {m['pdre_residual_rel']:>9.3e} "
                      f"{_num(m['pdre_residual_rel_traj']):>9.3e} "
                      f"{_num(m.get('equilibrium_are_rel_err')):>9.2e} "
                      f"{_num(orc['median_rel_err']):>10.3e} {_num(orc['max_rel_err']):>10.3e} "
                      f"{t:>8.0f}", flush=True)


def main(argv=None) -> None:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("part", choices=("cost", "accuracy"))
    ap.add_argument("--systems", nargs="+", default=None)
    ap.add_argument("--steps", type=int, default=3, help="cost: LM steps per solver")
    ap.add_argument("--epochs", type=int, default=3, help="cost: Adam epochs before them")
    ap.add_argument("--solvers", nargs="+", choices=SOLVERS, default=list(SOLVERS),
                    help="accuracy: the solvers to train with")
    ap.add_argument("--cg-iters", type=int, default=None,
                    help="accuracy: lm_cg_iters of the cg training (default the option's)")
    args = ap.parse_args(argv)
    pin_threads(args.threads)
    if args.systems is None:
        args.systems = (["vdp", "lorenz", "quadtank", "vdp_chain3", "vdp_chain4"]
                        if args.part == "cost" else ["vdp", "duffing"])
    (cost if args.part == "cost" else accuracy)(args)


if __name__ == "__main__":
    main()
