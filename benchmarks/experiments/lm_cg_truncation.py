"""How many CG iterations a matrix-free stage-1 LM step needs: the damped model reached by
truncated CG against the exact (Cholesky) step on one linearization.

Run::

    python benchmarks/experiments/lm_cg_truncation.py [--system lorenz] [--iters 25 50 100 200 400]

Stage 1 of ``--system`` on the paper preset's LM settings after a short Adam phase (3 epochs,
20 000 samples, 500 Riccati targets, seed 0); then the rows of LM step 0 are linearized once
and, for the damping ``μ`` = 10⁻³, 10⁻², 10⁻¹ (``λ = μ · mean diag J Jᵀ``), it prints the
linear model's ``‖r + J δ‖² / ‖r‖²`` of the Cholesky step and of CG stopped after each
``--iters`` (``lm_cg_rtol`` off): where CG meets the Cholesky value, more iterations buy
nothing.  This chose ``lm_cg_iters = 200`` (docs/results.md); it uses the library's internals
(``riccati.problem.Problem``), which are not an API.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from kkl_casadi.least_squares import cg_solve  # noqa: E402
from kkl_casadi.options.stage1 import resolve_stage1_options  # noqa: E402
from kkl_casadi.riccati import train_info_inv  # noqa: E402
from kkl_casadi.riccati.pdre import pdre_terms  # noqa: E402
from kkl_casadi.riccati.problem import Problem  # noqa: E402
from kkl_casadi.systems import get_system  # noqa: E402
from kkl_casadi.weights import check_weights  # noqa: E402

from common import arguments, pin_threads  # noqa: E402


def main(argv=None) -> None:
    ap = arguments(__doc__, threads=1)
    ap.add_argument("--system", default="lorenz")
    ap.add_argument("--iters", type=int, nargs="+", default=[25, 50, 100, 200, 400])
    args = ap.parse_args(argv)
    pin_threads(args.threads)
    s = get_system(args.system)
    opts = dict(epochs=3, n_train=20_000, n_val=5_000, polish_n=20_000, sup_n=500, patience=4,
                polish_iters=0)
    model = train_info_inv(s, 1.0, 1.0, preset="paper", seed=0, progress=False,
                           options=opts).info_inv
    cfg = resolve_stage1_options("paper", opts)
    Qn, Rn = check_weights(1.0, 1.0, s.nx, s.ny)
    problem = Problem(s, Qn, Rn, cfg, 0, None, "cpu")
    problem.prepare_targets()
    problem.bind(torch.float64)
    x_po = problem.x_tr_d[:cfg["polish_n"]]
    terms = pdre_terms(problem.st, x_po, problem.Rt)
    names = [k for k, _ in model.named_parameters()]
    params = {k: p.detach() for k, p in model.named_parameters()}
    rows = problem.lm_rows(model, 0, x_po, terms)
    dense = rows.linearize(params, {}, names)
    rows.solver = "cg"
    free = rows.linearize(params, {}, names)
    r = dense.r
    f0 = float(r @ r)
    g = free.jt(r)
    print(f"{s.name}: {r.numel()} rows, {g.numel()} weights; ‖r + J δ‖² / ‖r‖²")
    print(f"{'mu':>6} {'cholesky':>9} " + " ".join(f"{'CG ' + str(k):>8}" for k in args.iters))
    for mu in (1e-3, 1e-2, 1e-1):
        eye = torch.eye(dense.K.shape[0], dtype=dense.K.dtype)
        L = torch.linalg.cholesky(dense.K + mu * float(dense.K.diagonal().mean()) * eye)
        exact = float((r + dense.solve(L)[1]).square().sum()) / f0
        lam = mu * free.gram_scale
        cells = []
        for k in args.iters:
            d, _ = cg_solve(lambda v, lam=lam: free.jt(free.jv(v)) + lam * v, -g, max_iter=k,
                            rtol=1e-14)
            cells.append(float((r + free.jv(d)).square().sum()) / f0)
        print(f"{mu:>6g} {exact:>9.4f} " + " ".join(f"{c:>8.4f}" for c in cells))


if __name__ == "__main__":
    main()
