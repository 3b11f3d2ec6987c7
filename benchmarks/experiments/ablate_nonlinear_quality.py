"""Van der Pol stage 2 and its ablations, judged as tests/test_kkl_nonlinear.py judges them, over
several stage-2 seeds; and the remaking of that test's committed stage-1 network.

The companion of ``tests/test_kkl_nonlinear.py`` (issue 39): it imports that module, so the
training options, the ablations and the two criteria are the test's own, not copies.  For each
case — ``trained`` (kkl_opt_latent as the library trains it), ``no_l_opt`` (w_opt = 0),
``gain_term_only`` (the latent ℓ_opt without its (ψ̂ + Ψ̂_opt ∂τ̂/∂z) e term) and
``hessian_flipped`` (the sign of ∂²τ̂/∂z²·φ̂ in ψ̂ flipped, in ℓ_opt and in the LM rows) — and
each ``--seeds`` value it trains stage 2 on ``tests/data/vdp_info_inv.pt`` and prints

* E, the error response of the observer from initial errors of norm 0.05 at 64 states of the
  limit cycle against the P̂⁻¹-gain observer's (relative squared mismatch over 6 s), with
  pass/fail against the test's bound ``E_BOUND`` (the trained case must pass, every ablation
  fail);
* G, the relative squared mismatch of Ψ̂_KKL and P̂⁻¹CᵀR⁻¹C at 64 points of the cycle, against
  ``G_BOUND``;
* the stage-2 validation metrics l_pde, l_inv, l_opt_rel.

``--make-stage1 DIR`` instead trains the stage-1 network the test uses (Van der Pol, Q = R = 1,
the smoke preset with the options below, seed 0) into ``DIR`` (``DIR/info_inv.pt``; copy it to
``tests/data/vdp_info_inv.pt``).

Run:  python benchmarks/experiments/ablate_nonlinear_quality.py [--seeds 0 1 2 3]
      [--cases trained no_l_opt gain_term_only hessian_flipped] [--json PATH]
      python benchmarks/experiments/ablate_nonlinear_quality.py --make-stage1 runs/vdp_stage1
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))                   # benchmarks/common.py
sys.path.insert(0, str(HERE.parent.parent / "tests"))  # the test module judged here

from common import arguments, pin_threads, write_json  # noqa: E402

#: the stage-1 options of tests/data/vdp_info_inv.pt (over the smoke preset)
STAGE1 = {"epochs": 200, "n_train": 8192, "polish_iters": 1500, "polish_n": 4096,
          "sup_n": 4000, "patience": 200, "polish_chunk": 100, "ckpt_every": 50}


def make_stage1(out: Path) -> None:
    from kkl_casadi import systems
    from kkl_casadi.riccati import train_info_inv
    import test_kkl_nonlinear as t

    _, met = train_info_inv(systems.van_der_pol(), t.Q_W, t.R_W, preset="smoke", seed=0,
                            out=out, progress=False, options=STAGE1)
    print(f"{out / 'info_inv.pt'}: pdre_residual_rel {met['pdre_residual_rel']:.4g}, "
          f"along trajectories {met['pdre_residual_rel_traj']:.4g}, λ_min(P̂⁻¹) "
          f"{met['lambda_min_pinv']:.3g}")


def main(argv=None) -> int:
    ap = arguments(__doc__, threads=1, json_out=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--cases", nargs="+", default=None)
    ap.add_argument("--make-stage1", type=Path, default=None, metavar="DIR")
    args = ap.parse_args(argv)
    pin_threads(args.threads)
    if args.make_stage1 is not None:
        make_stage1(args.make_stage1)
        return 0

    import pytest
    import torch
    import test_kkl_nonlinear as t

    cases = args.cases or list(t.CASES)
    unknown = sorted(set(cases) - set(t.CASES))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; choose from {list(t.CASES)}")
    sysm = t.systems.van_der_pol()
    info = t.load_info_inv(t.DATA, system=sysm)
    rows, bad = [], 0
    print(f"{'case':<16} {'seed':>4} {'E':>9} {'E<' + str(t.E_BOUND):>8} {'G':>9} "
          f"{'G<' + str(t.G_BOUND):>8} {'l_pde':>9} {'l_inv':>9} {'l_opt_rel':>9} {'s':>6}")
    for case in cases:
        for seed in args.seeds:
            t0 = time.perf_counter()
            mp = pytest.MonkeyPatch()
            try:
                obs, met = t._train(case, sysm, info, mp, seed=seed)
            finally:
                mp.undo()
            gen = torch.Generator().manual_seed(100)
            E = t.error_mismatch(obs, info, t.limit_cycle(64, gen), 0.05, gen)
            G = t.gain_mismatch(obs, info, t.limit_cycle(64, torch.Generator().manual_seed(123)))
            e_ok, g_ok = E < t.E_BOUND, G < t.G_BOUND
            # the test's verdict: the trained case passes E, every ablation fails it
            wrong = (not e_ok) if case == "trained" else e_ok
            bad += int(wrong)
            secs = time.perf_counter() - t0
            print(f"{case:<16} {seed:>4} {E:>9.4f} {'pass' if e_ok else 'FAIL':>8} {G:>9.4f} "
                  f"{'pass' if g_ok else 'FAIL':>8} {met['l_pde']:>9.2e} {met['l_inv']:>9.2e} "
                  f"{met['l_opt_rel']:>9.3g} {secs:>6.1f}" + ("   <- not as the test wants"
                                                                 if wrong else ""))
            rows.append({"case": case, "seed": seed, "E": E, "G": G, "E_pass": e_ok,
                         "G_pass": g_ok, "l_pde": met["l_pde"], "l_inv": met["l_inv"],
                         "l_opt_rel": met["l_opt_rel"], "seconds": secs})
    if args.json is not None:
        write_json(args.json, {"E_BOUND": t.E_BOUND, "G_BOUND": t.G_BOUND, "rows": rows})
    print(f"{bad} of {len(rows)} runs not as the test wants them")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
