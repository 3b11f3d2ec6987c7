"""Issue 41: the trajectory-consistency phase as a one-factor ablation on trained runs.

For every learned variant of each run, the same network with and without the
trajectory-consistency phase (:mod:`kkl_casadi.kkl.shooting`): the run's own stage-2
checkpoint (Adam, then the LM polish) is the "without"; "with" continues it by
``--iters`` shooting iterations, exactly what a training with ``shoot_iters`` set does after
the same two phases (same seeds; only the last phase is added).  Both are scored on the
run's **validation** trajectories (:func:`~kkl_casadi.evaluation.plant.validation_seed` of the
run seed; never its test trajectories), Test N and Test M of the plant's protocol, beside the
yardstick's filters (``ekf``, ``ukf`` with the run's Q, R) on the same trajectories.

A variant trained with restarts (``restarts`` > 1, e.g. the catalogue's ``lorenz``) is not
continued but retrained, every restart with the phase: only the main checkpoint is copied.

Run:  python benchmarks/experiments/shooting_ablation.py RUN_DIR [RUN_DIR ...]
      [--iters 300] [--window 1.0] [--batch 32] [--variants ...] [--json PATH]
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import (arguments, baselines, load_learned, load_run, load_stage1,  # noqa: E402
                    pin_threads, qube_alpha_rmse, timed, write_json)

from kkl_casadi.evaluation.metrics import evaluate_observers  # noqa: E402
from kkl_casadi.evaluation.plant import validation_seed  # noqa: E402
from kkl_casadi.evaluation.yardstick import LEARNED  # noqa: E402
from kkl_casadi.kkl import train_observer  # noqa: E402
from kkl_casadi.kkl.checkpoint import observer_path  # noqa: E402


def with_shooting(system, info, run, obs, opts, tmp: Path):
    """``obs`` continued by the shooting phase: its checkpoint copied to ``tmp`` and trained
    on with the phase's options (:func:`~kkl_casadi.kkl.train_observer` goes on from a
    checkpoint that has not reached the phase); the run's files are not touched."""
    src = observer_path(run.dir / "stage2", obs.name)
    dst = observer_path(tmp / obs.name, obs.name)
    dst.parent.mkdir(parents=True)
    shutil.copyfile(src, dst)
    with timed() as clock:
        shot, m = train_observer(system, info, run.Q, run.R, variant=obs.name,
                                 preset=obs.meta["preset"], seed=obs.meta["seed"],
                                 out=dst.parent, progress=False, options=opts)
    return shot, clock.seconds, m


def recordings(system, observers):
    """α RMSE (modulo 2π, from the first time + 2 s) on the eight Qube recordings, printed
    for the choice split (1 3 5 7) and the report split (2 4 6 8) apart."""
    rows = qube_alpha_rmse(system, observers)
    for split, ids in (("choice 1 3 5 7", (1, 3, 5, 7)), ("report 2 4 6 8", (2, 4, 6, 8))):
        print(f"  recordings {split}, α RMSE (median):")
        for n in observers:
            vals = [rows[i][n] for i in ids]
            fin = [v for v in vals if v is not None]
            med = f"{np.median(fin):.3f}" if len(fin) == len(vals) else "div"
            print(f"    {n:22s} " + " ".join("  div" if v is None else f"{v:.3f}"
                                               for v in vals) + f"   {med}")
    return rows


def main():
    ap = arguments(__doc__, json_out=True)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--window", type=float, default=1.0)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--w-latent", type=float, default=1.0)
    ap.add_argument("--variants", nargs="+", default=None)
    ap.add_argument("--n-traj", type=int, default=100)
    args = ap.parse_args()
    pin_threads(None)
    opts = dict(shoot_iters=args.iters, shoot_window=args.window, shoot_batch=args.batch,
                shoot_lr=args.lr, w_traj_latent=args.w_latent)
    out = {"options": opts, "runs": {}}
    for rd in args.runs:
        run = load_run(rd)
        system = run.system
        info = load_stage1(rd)
        names = [n for n in (args.variants or LEARNED) if n != "kkl_regress"]
        learned = load_learned(rd, system, names, missing_ok=True)
        observers, secs = {}, {}
        for name, obs in learned.items():
            with tempfile.TemporaryDirectory() as tmp:
                shot, s, m = with_shooting(system, info, run, obs, opts, Path(tmp))
            observers[name], observers[f"{name}+shoot"] = obs, shot
            secs[name] = s
            print(f"{rd.name} {name}: {s:.0f} s for {args.iters} shooting iterations; "
                  f"validation ℓ_traj {m['l_traj_start']:.4g} before, {m['l_traj']:.4g} with "
                  f"the weights kept (iteration {m['shoot_kept']})", flush=True)
        base = baselines(system, info, run.Q, run.R)
        refs = {k: base[k] for k in ("ekf", "ukf")}
        ev = evaluate_observers(system, {**observers, **refs}, ("N", "M"),
                                seed=validation_seed(run.seed), n_traj=args.n_traj,
                                progress=False, keep_trajectories=False, n_boot=1)
        res = {"seconds": secs, "validation": {}}
        for test in ("N", "M"):
            blk = ev.block[test]
            r = {n: blk[n]["rmse"] for n in {**observers, **refs}}
            yard = min((v for k, v in r.items() if k in refs and v is not None
                        and np.isfinite(v)), default=float("nan"))
            res["validation"][test] = {"rmse": r, "yardstick": yard}
            print(f"  validation Test {test} (yardstick {yard:.4f}):")
            for name in learned:
                a, b = r[name], r[f"{name}+shoot"]
                fa = "div" if a is None else f"{a:.4f} ({a / yard:.2f}×)"
                fb = "div" if b is None else f"{b:.4f} ({b / yard:.2f}×)"
                print(f"    {name:16s} {fa:>18s}  ->  {fb:>18s}")
        if system.name in ("qube_servo2", "qube_servo2_theta"):
            res["recordings"] = recordings(system, {**observers, **refs})
        out["runs"][str(rd)] = res
    write_json(args.json, out)


if __name__ == "__main__":
    torch.set_num_threads(2)
    main()
