"""Cost of a run against the state dimension: every stage's wall time and the peak memory on the
chain of coupled Van der Pol oscillators, nx = 2, 4, 6, 8, with the growth exponent.

Run (alone: one heavy job at a time)::

    python benchmarks/bench_scaling.py [--preset quick] [--nx 2 4 6 8] [--fraction 1]
                                       [--jobs 1] [--no-compare-R] [--keep DIR]

For each ``nx`` it runs ``kkl-casadi run vdp_chain<nx/2>`` (``n = 1`` is Van der Pol on the
chain's domain, :func:`kkl_casadi.systems.vdp_chain`) in a fresh process (``--jobs`` worker
processes for the trainings; 1 times every stage in series) and prints from its files:
stage 1 per R (``stage1.json`` ``train_seconds``: Adam and polish; ``_R2`` the comparison
weight's), each stage-2 variant (``stage2_*.json``), the evaluation with baselines, figures and
report
(``metrics.json`` ``wall_seconds``), the whole run and the process's peak RSS.  The last row
is the exponent ``p`` of the least-squares fit ``time ∝ nx^p`` over the plants of the table.

``--fraction F < 1`` scales the iteration counts of both stages (Adam epochs, the stage-1
polish, stage-2 iterations and LM steps, the early-stopping patience) by ``F``, keeping
every size (samples, rows, networks, trajectories) — the cost of each stage per iteration,
for a table in minutes; the columns are then not a run's time, and say so.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from common import arguments

STAGE1_ITERS = ("epochs", "polish_iters", "patience")
STAGE2_ITERS = ("iters", "lm_steps")


def _system(nx: int, preset: str, fraction: float):
    """The chain plant for ``nx``: its catalogue name when nothing is scaled (worker processes
    can load it), else the system with the scaled iteration counts."""
    from kkl_casadi import SymbolicSystem
    from kkl_casadi.options import STAGE1_PRESETS, STAGE2_PRESETS
    from kkl_casadi.systems import vdp_chain

    if fraction == 1.0 and nx > 2:
        return f"vdp_chain{nx // 2}"
    s = vdp_chain(nx // 2)
    if fraction == 1.0:   # one oscillator: no catalogue name of its own
        return s
    o1 = {k: max(1, math.ceil(fraction * STAGE1_PRESETS[preset][k])) for k in STAGE1_ITERS
          if STAGE1_PRESETS[preset][k]}
    o2 = {k: max(1, math.ceil(fraction * STAGE2_PRESETS[preset][k])) for k in STAGE2_ITERS
          if STAGE2_PRESETS[preset][k]}
    return SymbolicSystem(s.x, s.f_expr, s.h_expr, domain=s.domain, init_box=s.init_box,
                          name=s.name, state_names=s.state_names, output_names=s.output_names,
                          stage1_options=o1, stage2_options=o2)


def _child(nx: int, preset: str, fraction: float, jobs: int, compare_r: bool, out: Path):
    """One run in this process; prints its timings as one JSON line."""
    import resource

    from kkl_casadi.job.pipeline import run

    system = _system(nx, preset, fraction)
    if not isinstance(system, str):   # worker processes load a system by its name only
        jobs = 1
    m = run(system, preset=preset, seed=0, out=out, progress=False, compare_R=compare_r,
            jobs=jobs)
    row = {"nx": nx, "total": m["total_seconds"], "evaluation": m["wall_seconds"]["evaluation"],
           "training": m["wall_seconds"]["training"],
           "stage1": json.loads((out / "stage1" / "stage1.json").read_text())["train_seconds"]}
    if compare_r:
        row["stage1_R2"] = json.loads((out / "compare_R" / "stage1" / "stage1.json")
                                      .read_text())["train_seconds"]
        for f in sorted((out / "compare_R" / "stage2").glob("stage2_*.json")):
            row[f.stem.removeprefix("stage2_") + "_R2"] = json.loads(f.read_text())[
                "train_seconds"]
    for f in sorted((out / "stage2").glob("stage2_*.json")):
        row[f.stem.removeprefix("stage2_")] = json.loads(f.read_text())["train_seconds"]
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    row["peak_rss_gb"] = max(self_kb, kids_kb) / 2 ** 20
    print("ROW " + json.dumps(row), flush=True)


def _exponent(nx, t) -> float:
    ok = [(a, b) for a, b in zip(nx, t) if b and b > 0]
    if len(ok) < 2:
        return float("nan")
    a, b = np.log(np.array(ok)).T
    return float(np.polyfit(a, b, 1)[0])


def main(argv=None) -> None:
    ap = arguments(__doc__)
    ap.add_argument("--preset", default="quick", choices=("smoke", "quick", "paper"))
    ap.add_argument("--nx", type=int, nargs="+", default=[2, 4, 6, 8])
    ap.add_argument("--fraction", type=float, default=1.0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--no-compare-R", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs in this folder")
    ap.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if any(n < 2 or n % 2 for n in args.nx):
        raise SystemExit("--nx takes even state dimensions >= 2 (two states per oscillator)")
    if not 0 < args.fraction <= 1:
        raise SystemExit("--fraction must be in (0, 1]")
    if args.child is not None:
        _child(args.child, args.preset, args.fraction, args.jobs, not args.no_compare_R,
               args.child_out)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        base = args.keep or Path(tmp)
        for nx in args.nx:
            cmd = [sys.executable, __file__, "--child", str(nx), "--child-out",
                   str(base / f"chain_nx{nx}"), "--preset", args.preset, "--fraction",
                   str(args.fraction), "--jobs", str(args.jobs)]
            if args.no_compare_R:
                cmd.append("--no-compare-R")
            res = subprocess.run(cmd, capture_output=True, text=True)
            line = [ln for ln in res.stdout.splitlines() if ln.startswith("ROW ")]
            if res.returncode or not line:
                raise SystemExit(f"nx={nx} failed:\n{res.stderr[-3000:]}")
            rows.append(json.loads(line[0][4:]))
            print(f"nx={nx}: {rows[-1]['total']:.0f} s", file=sys.stderr, flush=True)
    scaled = "" if args.fraction == 1 else f", {args.fraction:g} of the iterations"
    print(f"preset {args.preset}{scaled}, jobs {args.jobs}; seconds (peak RSS in GB)")
    cols = ["stage1"] + (["stage1_R2"] if not args.no_compare_R else []) + sorted(
        {k for r in rows for k in r} - {"nx", "total", "evaluation", "training", "stage1",
                                        "stage1_R2", "peak_rss_gb"}) + [
        "evaluation", "total", "peak_rss_gb"]
    print(f"{'nx':>4} " + " ".join(f"{c:>15}" for c in cols))
    for r in rows:
        print(f"{r['nx']:>4} " + " ".join(f"{r.get(c, float('nan')):>15.2f}" for c in cols))
    nxs = [r["nx"] for r in rows]
    print(f"{'p':>4} " + " ".join(f"{_exponent(nxs, [r.get(c) for r in rows]):>15.2f}"
                                  for c in cols))


if __name__ == "__main__":
    main()
