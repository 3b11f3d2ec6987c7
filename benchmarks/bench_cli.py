"""Stand-alone ``kkl-casadi train-observer`` against the same stage-2 training inside ``run``.

Issue 43: the stand-alone commands must train within 1.2× the time of the same training inside
``kkl-casadi run`` (one torch thread policy, ``kkl_casadi.job.pipeline.TRAIN_THREADS``).  The
script runs, as a user would, in a scratch folder:

1. ``kkl-casadi run PLANT --preset P --seed S --no-compare-R --jobs J --out WORK/run``, stopped
   with SIGTERM (exit 143, the checkpoints kept) as soon as the variant's ``stage2_*.json`` is
   written (``--full-run``: let it finish, evaluation included);
2. ``kkl-casadi train-observer PLANT --info WORK/run/stage1 --variant V --preset P --seed S
   --out WORK/alone``: the same stage-2 training on the same P̂⁻¹, stand-alone.

It prints, side by side, the stage-2 ``train_seconds`` each wrote (the training itself, the
same clock in both), the stand-alone command's wall time (imports and start-up included) and
their ratio.  PLANT is a catalogue system, or, with ``--stage1-set`` / ``--stage2-set``, the
catalogue system with those options (``SymbolicSystem.stage1_options`` / ``stage2_options``,
written to WORK/bench_cli_plant.py), e.g. the quick preset with few iterations.  The child
processes inherit this environment: no ``OMP_NUM_THREADS`` is set for them, so that the
comparison is the one a user gets.

Run (one heavy job at a time on shared machines)::

    python benchmarks/bench_cli.py                      # vdp, smoke, kkl_opt
    python benchmarks/bench_cli.py --preset quick --stage1-set '{"epochs": 3, "polish_iters": 0}' \\
        --stage2-set '{"iters": 300}'
    python benchmarks/bench_cli.py --run-jobs 2         # the run's training in a worker process

Numbers are printed; nothing is timed in tests.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import arguments

_PLANT = '''\
from kkl_casadi.systems import get_system


def plant():
    s = get_system({system!r})
    s.stage1_options = dict(s.stage1_options, **{stage1!r})
    s.stage2_options = dict(s.stage2_options, **{stage2!r})
    return s
'''


def _plant(work: Path, system: str, stage1: dict, stage2: dict) -> str:
    if not stage1 and not stage2:
        return system
    (work / "bench_cli_plant.py").write_text(_PLANT.format(system=system, stage1=stage1,
                                                           stage2=stage2))
    return "bench_cli_plant:plant"


def _env(work: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(work)] + [p for p in
                                                       [env.get("PYTHONPATH")] if p])
    return env


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "kkl_casadi", *map(str, args)]


def run_inside(work: Path, plant: str, a, variant_json: str) -> tuple[float, dict]:
    """The run, until the variant's stage-2 metrics are written (or to its end)."""
    out = work / "run"
    cmd = _cli("run", plant, "--preset", a.preset, "--seed", a.seed, "--no-compare-R",
               "--jobs", a.run_jobs, "--out", out, "--quiet")
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=work, env=_env(work), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    target = out / "stage2" / variant_json
    try:
        while proc.poll() is None:
            if not a.full_run and target.is_file():
                proc.send_signal(signal.SIGTERM)  # exit 143, the checkpoints kept
                break
            time.sleep(0.05)
        _, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    wall = time.perf_counter() - t0
    if not target.is_file():
        raise SystemExit(f"the run wrote no {target} (exit {proc.returncode}):\n{err[-2000:]}")
    return wall, json.loads(target.read_text())


def run_alone(work: Path, plant: str, a, variant_json: str) -> tuple[float, dict]:
    out = work / "alone"
    cmd = _cli("train-observer", plant, "--info", work / "run" / "stage1", "--variant",
               a.variant, "--preset", a.preset, "--seed", a.seed, "--out", out, "--quiet")
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=work, env=_env(work), capture_output=True, text=True,
                         timeout=3600)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"train-observer failed (exit {res.returncode}):\n"
                         f"{res.stderr[-2000:]}")
    return wall, json.loads((out / variant_json).read_text())


def main() -> None:
    ap = arguments(__doc__, seed=0)
    ap.add_argument("--system", default="vdp", help="catalogue system")
    ap.add_argument("--preset", default="smoke", choices=("smoke", "quick", "paper"))
    ap.add_argument("--variant", default="kkl_opt",
                    help="the stage-2 variant (kkl_opt, kkl_opt_latent, kkl_contract, "
                         "kkl_heuristic)")
    ap.add_argument("--stage1-set", type=json.loads, default={},
                    help="stage-1 options over the preset, as JSON")
    ap.add_argument("--stage2-set", type=json.loads, default={},
                    help="stage-2 options over the preset, as JSON")
    ap.add_argument("--run-jobs", type=int, default=1,
                    help="--jobs of the run (1: its trainings in its own process)")
    ap.add_argument("--full-run", action="store_true",
                    help="let the run finish (evaluation included) instead of stopping it "
                         "once the variant is trained")
    ap.add_argument("--work", type=Path, default=None,
                    help="scratch folder (default: a temporary one, removed afterwards)")
    a = ap.parse_args()
    variant_json = f"stage2_{a.variant}.json"
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        work = (a.work or Path(tmp)).resolve()
        work.mkdir(parents=True, exist_ok=True)
        plant = _plant(work, a.system, a.stage1_set, a.stage2_set)
        run_wall, inside = run_inside(work, plant, a, variant_json)
        alone_wall, alone = run_alone(work, plant, a, variant_json)
    t_in, t_alone = float(inside["train_seconds"]), float(alone["train_seconds"])
    print(f"\n{a.system} preset {a.preset} seed {a.seed}, stage 2 {a.variant} "
          f"({alone.get('iters')} iterations, {alone.get('lm_steps')} LM steps); "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"{os.cpu_count()} cores")
    print(f"  {'':34s} {'inside run':>11s} {'stand-alone':>12s} {'ratio':>7s}")
    print(f"  {'stage-2 train_seconds':34s} {t_in:11.2f} {t_alone:12.2f} "
          f"{t_alone / t_in if t_in > 0 else float('nan'):7.2f}   (target <= 1.2)")
    print(f"  {'command wall time (s)':34s} {'—':>11s} {alone_wall:12.2f}   "
          f"(run until {a.variant} trained: {run_wall:.1f} s, with stage 1 and "
          f"{'its evaluation' if a.full_run else 'the variants before it'})")
    same = all(abs(float(inside[k]) - float(alone[k])) <= 1e-12 * max(1.0, abs(inside[k]))
               for k in ("l_pde", "l_inv") if k in inside and k in alone)
    print(f"  same validation losses (l_pde, l_inv) in both: {same}")


if __name__ == "__main__":
    main()
