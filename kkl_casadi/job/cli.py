"""``kkl-casadi`` command line (DESIGN.md contracts).

::

    kkl-casadi run SYSTEM [--preset smoke|quick|paper] [--R R] [--Q Q] [--seed S] [--out DIR]
                          [--device cpu|cuda]
    kkl-casadi evaluate DIR [--device cpu|cuda]
    kkl-casadi train-info SYSTEM [--R R] [--Q Q] [--preset ...] [--seed S] [--out DIR]
    kkl-casadi train-observer SYSTEM --info DIR [--variant opt|opt_latent|contract|heuristic]
                          [--R R] [--Q Q] [--preset ...] [--seed S] [--out DIR]

SYSTEM is a catalogue name (vdp, duffing, lorenz, rossler) or ``package.module:function``
returning a :class:`kkl_casadi.SymbolicSystem`.  R and Q are a number (times the identity) or a
JSON matrix such as ``"[[1, 0], [0, 2]]"``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from ..errors import KKLError

PRESETS = ("smoke", "quick", "paper")


def _matrix(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither a number nor a JSON matrix like '[[1, 0], [0, 1]]'") from None


def _common(p: argparse.ArgumentParser, system: bool = True) -> None:
    if system:
        p.add_argument("system", help="catalogue name (vdp, duffing, lorenz, rossler) or "
                                      "package.module:function")
        p.add_argument("--preset", choices=PRESETS, default="quick")
        p.add_argument("--R", type=_matrix, default=1.0,
                       help="measurement weight: number (R·I) or JSON matrix (default 1)")
        p.add_argument("--Q", type=_matrix, default=None,
                       help="process weight: number or JSON matrix (default I)")
        p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    p.add_argument("--quiet", action="store_true", help="no progress bars, warnings only")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="kkl-casadi", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="whole pipeline: stage 1, stage 2, baselines, evaluation")
    _common(p)
    p.add_argument("--out", default=None, help="output directory (default runs/SYSTEM_PRESET)")
    p.add_argument("--no-compare-R", action="store_true",
                   help="skip the second kkl_opt trained with the other R (Figs 3-4)")
    p = sub.add_parser("evaluate", help="re-run the evaluation from a run directory")
    p.add_argument("out", help="directory written by `kkl-casadi run`")
    _common(p, system=False)
    p = sub.add_parser("train-info", help="stage 1: learn the inverse information matrix")
    _common(p)
    p.add_argument("--out", default=None, help="output directory (default runs/SYSTEM_info)")
    p = sub.add_parser("train-observer", help="stage 2: learn one KKL observer")
    _common(p)
    p.add_argument("--info", required=True, help="stage-1 directory or checkpoint")
    p.add_argument("--variant", choices=("opt", "opt_latent", "contract", "heuristic"),
                   default="opt")
    p.add_argument("--out", default=None, help="output directory (default runs/SYSTEM_obs)")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    progress = not args.quiet
    try:
        return _dispatch(args, progress)
    except KKLError as exc:
        print(f"kkl-casadi: error: {exc}", file=sys.stderr)
        return 2


def _dispatch(args, progress: bool) -> int:
    from pathlib import Path

    from . import pipeline
    from ..systems import get_system
    from ..weights import check_weights

    if args.cmd == "run":
        m = pipeline.run(args.system, preset=args.preset, R=args.R, Q=args.Q, seed=args.seed,
                         out=args.out, device=args.device, progress=progress,
                         compare_R=not args.no_compare_R)
        _summary(m)
        return 0
    if args.cmd == "evaluate":
        m = pipeline.evaluate(args.out, device=args.device, progress=progress)
        _summary(m)
        return 0
    system = get_system(args.system)
    Q, R = check_weights(1.0 if args.Q is None else args.Q, args.R, system.nx, system.ny)
    if args.cmd == "train-info":
        from ..riccati import train_info
        out = Path(args.out or f"runs/{system.name}_info")
        pipeline._out_dir(out, system.name, args.preset)
        _, m = train_info(system, Q, R, preset=args.preset, seed=args.seed, out=out,
                          device=args.device, progress=progress)
        print(json.dumps(m, indent=2, default=str))
        return 0
    from ..riccati import load_info_inv
    from ..kkl import train_observer
    info = load_info_inv(args.info)
    out = Path(args.out or f"runs/{system.name}_obs")
    pipeline._out_dir(out, system.name, args.preset)
    _, m = train_observer(system, info, Q, R, variant=args.variant, preset=args.preset,
                          seed=args.seed, out=out, device=args.device, progress=progress)
    print(json.dumps(m, indent=2, default=str))
    return 0


def _summary(m: dict) -> None:
    print(f"\n{m['system']} ({m['preset']}): Test M / Test W RMSE")
    for name, r in m["evaluation"]["M"].items():
        w = m["evaluation"]["W"].get(name, {}).get("rmse")
        print(f"  {name:15s} {r['rmse']:.4f}   {w if w is None else f'{w:.4f}'}"
              f"   diverged {r['diverged']}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
