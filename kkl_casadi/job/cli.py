"""``kkl-casadi`` command line: the whole pipeline, or one stage of it (see docs/design.md).

::

    kkl-casadi run SYSTEM [--preset smoke|quick|paper] [--R R] [--Q Q] [--seed S] [--out DIR]
                          [--device cpu|cuda] [--json]
    kkl-casadi evaluate DIR [--device cpu|cuda] [--json]
    kkl-casadi export RUN_DIR [--variant ...] [--out DIR] [--c]
    kkl-casadi estimate RUN_DIR --data FILE.csv [--variant NAME|all] [--time COL] [--y COL,...]
                          [--u COL,...] [--reference COL,...] [--window T0:T1] [--x0 X,...]
                          [--out DIR] [--json]
    kkl-casadi train-info SYSTEM [--R R] [--Q Q] [--preset ...] [--seed S] [--out DIR] [--json]
    kkl-casadi train-observer SYSTEM [--info DIR] [--variant kkl_opt|kkl_opt_latent|...]
                          [--R R] [--Q Q] [--preset ...] [--seed S] [--out DIR] [--json]
    kkl-casadi --version

Every subcommand takes ``--quiet`` or ``-v`` / ``-vv``.

SYSTEM is a catalogue name (vdp, duffing, vdp_cubic, quadtank, lorenz, rossler, forced_vdp,
...: the table in README.md) or ``package.module:function`` returning a
:class:`kkl_casadi.SymbolicSystem`.  R and Q are a number (times the identity) or a JSON
matrix such as ``"[[1, 0], [0, 2]]"``.

Console: stdout gets the result (a table, or JSON with ``--json``) and where the files are;
stderr gets progress bars when it is a terminal, warnings and a few milestones (the start
line: preset, its expected duration, the output folder); ``-v`` adds the stages' details,
``-vv`` their debug lines, ``--quiet`` leaves warnings only.  ``kkl-casadi --version`` prints
the versions of kkl-casadi and its key dependencies.

Exit status: 0 on success; 2 for an error the user can fix (bad option, bad system, unusable
checkpoint, an exception raised by the user's own system module or function), reported as one
line ``kkl-casadi: error: ...`` on stderr; 130 when interrupted (Ctrl-C) and 143 when
terminated (SIGTERM, e.g. a batch scheduler's time limit), with one line saying how to resume:
the worker processes are stopped first, and the checkpoints written so far are kept.  Any
other exception is a bug of kkl-casadi and shows its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

from ..errors import USER_ERRORS, ConfigError
from ..options.variants import LEARNED, LEGACY_VARIANTS, REGRESS
from .console import (MILESTONE_LOGGERS, ConsoleFormatter, VersionAction, console,  # noqa: F401
                      estimate_summary, is_terminal, run_summary, stage_summary,
                      standalone_training, sweep_summary)
from .usercode import one_line, user_code_error, with_user_location

PRESETS = ("smoke", "quick", "paper")


def _variant_arg(name: str) -> str:
    """``--variant``: a name of :data:`kkl_casadi.options.LEARNED`; a 0.1 spelling is taken
    with a one-line warning."""
    if name in LEGACY_VARIANTS:
        new = LEGACY_VARIANTS[name]
        print(f"kkl-casadi: warning: --variant {name} is spelled {new} since kkl-casadi 0.2.0 "
              "(the old spelling stops working in 0.3.0)", file=sys.stderr)
        return new
    if name not in LEARNED:
        raise argparse.ArgumentTypeError(f"unknown variant {name!r}; choose one of "
                                         f"{', '.join(LEARNED)}")
    return name
#: exit status for errors the user can fix, on Ctrl-C (128 + SIGINT) and SIGTERM (128 + 15)
EXIT_USAGE, EXIT_INTERRUPTED, EXIT_TERMINATED = 2, 130, 143


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread: it unwinds the run exactly as Ctrl-C does."""


def _on_sigterm(signum, frame):
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the cleanup
    raise _Terminated

_SYSTEM_TEXT = """\
SYSTEM is a catalogue name (vdp, duffing, vdp_cubic, quadtank, lorenz, rossler, forced_vdp,
...: the table in README.md) or package.module:function returning a
kkl_casadi.SymbolicSystem (the current directory is searched last).
R and Q are a number (times the identity) or a JSON matrix such as "[[1, 0], [0, 2]]".
"""
_CONSOLE_TEXT = """\
Output: stdout gets the result (a table; JSON with --json) and where the files are; stderr
gets progress bars on a terminal, warnings and a few milestones; -v adds the stages'
details, -vv their debug lines, --quiet leaves warnings only.
"""
_EXIT_RESUME = """\
Exit status: 0 success; 2 an error you can fix (one line on stderr says what to change);
130 interrupted (Ctrl-C), 143 terminated (SIGTERM): rerun the same command to resume
from the checkpoints.
Contracts and file formats: docs/design.md."""
_EPILOG = _SYSTEM_TEXT + "\n" + _CONSOLE_TEXT + "\n" + _EXIT_RESUME
#: evaluate and export take a run folder, not SYSTEM / R / Q: those come from its run.json
_EPILOG_EVALUATE = """\
DIR is a folder written by `kkl-casadi run`: its run.json gives the system, preset, seed, Q,
R and test input (none of them is an option here). The evaluation is redone from the models
saved in DIR, and metrics.json, report.md and the figures in DIR are rewritten.
""" + "\n" + _CONSOLE_TEXT + """
Exit status: 0 success; 2 an error you can fix (one line on stderr says what to change);
130 interrupted (Ctrl-C), 143 terminated (SIGTERM): the trained models are untouched, rerun
the same command to redo the evaluation.
Contracts and file formats: docs/design.md."""
_EPILOG_EXPORT = """\
RUN_DIR is a folder written by `kkl-casadi run`: its run.json gives the system (none of the
training options is an option here). Writes the observer's CasADi functions (phi, T, step, tau)
and P̂⁻¹ (info_inv.casadi), with observer.json (their signatures and usage), into OUT;
--c adds C sources, a header and an example main.c, built into ./main.

Exit status: 0 success; 2 an error you can fix (one line on stderr says what to change);
130 interrupted (Ctrl-C), 143 terminated (SIGTERM): rerun the same command.
Contracts and file formats: docs/design.md."""


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows ``(default: ...)`` after each option's help, except where the default is None or
    a flag's False (those options say in words what happens without them)."""

    def _get_help_string(self, action):
        if (action.default is None or action.default is False
                or isinstance(action, argparse._CountAction)):
            return action.help
        return super()._get_help_string(action)


def _matrix(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is neither a number nor a JSON matrix like '[[1, 0], [0, 1]]'") from None


def _common(p: argparse.ArgumentParser, system: bool = True) -> None:
    if system:
        p.add_argument("system", metavar="SYSTEM",
                       help="catalogue name (vdp, duffing, vdp_cubic, quadtank, lorenz, "
                            "rossler, forced_vdp, ...: the table in README.md) or "
                            "package.module:function returning a SymbolicSystem")
        p.add_argument("--preset", choices=PRESETS, default="quick",
                       help="training budget: smoke = untrained plumbing check (a minute "
                            "or two), quick = about 10 min for 2 states, paper = the paper's "
                            "N = 5e4 samples, about 20 min for 2 states on 2 cores, an hour "
                            "or more for 3 and about 2 h for 4 (stage 1's polish grows with "
                            "the entries of P⁻¹)")
        p.add_argument("--R", type=_matrix, default=None,
                       help="measurement weight: a number (R·I) or a JSON matrix (default: "
                            "the plant's, 1 unless the plant sets its own, e.g. lorenz 0.01)")
        p.add_argument("--Q", type=_matrix, default=None,
                       help="process weight: a number (Q·I) or a JSON matrix (default: the "
                            "plant's, the identity unless the plant sets its own)")
        p.add_argument("--seed", type=int, default=0,
                       help="seed of the training data, initialisation and evaluation draws")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where training and evaluation run")
    loud = p.add_mutually_exclusive_group()
    loud.add_argument("--quiet", action="store_true", help="no progress bars, warnings only")
    loud.add_argument("-v", "--verbose", action="count", default=0,
                      help="the stages' details on stderr (-vv: also their debug lines)")


def _names(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"{text!r}: give column names separated by commas")
    return names


def _numbers(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give numbers separated by commas, e.g. "
                                         "0,3.1416,0,0") from None


def _variant_or_all(name: str) -> str:
    return name if name == "all" else _variant_arg(name)


def _json_flag(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--json", action="store_true",
                   help=f"print {what} as JSON on stdout instead of the summary")


def build_parser() -> argparse.ArgumentParser:
    """The ``kkl-casadi`` argument parser (every subcommand's ``--help`` shows defaults)."""
    ap = argparse.ArgumentParser(
        prog="kkl-casadi", epilog=_EPILOG, formatter_class=_Formatter,
        description="Learn contracting, locally optimal KKL observers for a nonlinear system "
                    "given as a CasADi model: the whole pipeline, or one stage of it.")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    ap.add_argument("--version", action=VersionAction,
                    help="print the versions of kkl-casadi and its key dependencies, and exit")

    def add(name: str, text: str, epilog: str = _EPILOG) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=text, description=text, epilog=epilog,
                              formatter_class=_Formatter)

    p = add("run", "whole pipeline: stage 1, stage 2, baselines, evaluation, report")
    _common(p)
    p.add_argument("--out", default=None,
                   help="output directory; rerunning the same command resumes from its "
                        "checkpoints (default: runs/SYSTEM_PRESET)")
    p.add_argument("--no-compare-R", action="store_true",
                   help="skip the second kkl_opt trained with the other R (weight comparison)")
    p.add_argument("--input", default=None, metavar="SIGNAL",
                   help="systems with known inputs: the test signal driving plant and "
                        "observers, multisine[:F1,F2,...[@FILL]] or constant:V1,... "
                        "(default: the system's own, else the protocol's multisine)")
    p.add_argument("--seeds", type=int, nargs="+", default=None, metavar="S",
                   help="a sweep: one run per training seed in OUT/seed_<S>, then summary.json, "
                        "report.md and sweep_ratios.png in OUT (default: one run, --seed; "
                        "OUT defaults to runs/SYSTEM_PRESET_sweep)")
    p.add_argument("--jobs", type=int, default=None,
                   help="worker processes: with --seeds, seeds in parallel (processes on this "
                        "machine, or Ray tasks with --backend ray); without, the trainings of "
                        "the one run (both stage 1, then the stage-2 variants). The numbers "
                        "do not depend on it (default: 1 with --seeds, else the cores, at most "
                        "4, and 1 on a GPU)")
    p.add_argument("--backend", choices=("process", "ray"), default="process",
                   help="with --seeds: where the runs execute; ray needs "
                        "pip install \"kkl-casadi[ray]\" and uses RAY_ADDRESS if set")
    _json_flag(p, "the result table, the folder and its files (with --seeds: summary.json)")
    p = add("evaluate", "re-run the evaluation from the models saved in a run directory",
            _EPILOG_EVALUATE)
    p.add_argument("out", metavar="DIR", help="directory written by `kkl-casadi run`")
    _common(p, system=False)
    _json_flag(p, "the result table, the folder and its files")
    p = add("export", "deploy a trained observer: CasADi functions, and C sources with --c",
            _EPILOG_EXPORT)
    p.add_argument("run_dir", metavar="RUN_DIR", help="directory written by `kkl-casadi run`")
    p.add_argument("--variant", default=None, type=_variant_arg,
                   metavar="{" + ",".join(LEARNED) + "}",
                   help="which observer to export (default: the one the run chose on its "
                        "validation trajectories, metrics.json; kkl_opt_latent before the "
                        "run's evaluation)")
    p.add_argument("--out", default=None,
                   help="output directory (default: RUN_DIR/export/VARIANT)")
    p.add_argument("--c", action="store_true",
                   help="also C sources + header (CasADi code generator) and an example main "
                        "(reads 't y [u]' per line from stdin, a header allowed, steps by the "
                        "recorded times, prints x̂ per line), built with $CC, cc, gcc or clang")
    _common(p, system=False)
    p = add("estimate", "run a run's observers and baselines on recorded measurements (CSV)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="directory written by `kkl-casadi run`")
    p.add_argument("--data", required=True, metavar="FILE.csv",
                   help="the recording: comma separated, one header line naming the columns")
    p.add_argument("--variant", default="all", type=_variant_or_all,
                   metavar="{all," + ",".join(LEARNED) + "}",
                   help="the learned observer(s) to run beside ekf, ukf and pgain")
    p.add_argument("--time", default=None, metavar="COL",
                   help="the column of sample times in seconds, increasing; the steps may "
                        "vary (default: time, else t)")
    p.add_argument("--y", type=_names, default=None, metavar="COL,...",
                   help="the columns of the outputs, in the system's order (default: its "
                        "output names)")
    p.add_argument("--u", type=_names, default=None, metavar="COL,...",
                   help="systems with known inputs: the input columns (default: its input "
                        "names)")
    p.add_argument("--reference", type=_names, default=None, metavar="COL,...",
                   help="recorded states to score against: STATE (a column of that name) or "
                        "STATE=COLUMN (default: every column named like a state)")
    p.add_argument("--window", default=None, metavar="T0:T1",
                   help="the scoring window in seconds, either side may be left out "
                        "(default: the first time + 2 s to the end)")
    p.add_argument("--x0", type=_numbers, default=None, metavar="X,...",
                   help="the initial guess, one number per state (default: the measured "
                        "states from the first sample, the others from the system's guess)")
    p.add_argument("--out", default=None,
                   help="output directory (default: RUN_DIR/estimate_<data file stem>)")
    _common(p, system=False)
    _json_flag(p, "estimate.json")
    p = add("train-info", "stage 1 alone: learn the inverse information matrix P̂⁻¹")
    _common(p)
    p.add_argument("--out", default=None,
                   help="output directory (default: runs/SYSTEM_info)")
    _json_flag(p, "stage 1's metrics (stage1.json)")
    p = add("train-observer", "stage 2 alone: learn one KKL observer on a stage-1 result")
    _common(p)
    p.add_argument("--info", default=None,
                   help="stage-1 directory (written by train-info) or its checkpoint file "
                        "(default: none, which only kkl_regress takes: it needs no stage 1)")
    p.add_argument("--variant", default="kkl_opt", type=_variant_arg,
                   metavar="{" + ",".join(LEARNED) + "}", help="which observer to train")
    p.add_argument("--out", default=None, help="output directory (default: runs/SYSTEM_obs)")
    _json_flag(p, "the observer's stage-2 metrics (stage2_VARIANT.json)")
    return ap


def main(argv=None) -> int:
    """Run ``kkl-casadi`` with ``argv`` (default ``sys.argv[1:]``); return the exit status."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    args = build_parser().parse_args(argv)
    # progress bars only for a person watching: a terminal, and not --quiet
    progress = not args.quiet and is_terminal(sys.stderr)
    with _sigterm_as_interrupt(), console(args.verbose, args.quiet):
        try:
            # log records go through tqdm.write, so they never glue onto a progress bar
            with logging_redirect_tqdm():
                return _dispatch(args, progress)
        except USER_ERRORS as exc:
            return _error(with_user_location(exc))
        except KeyboardInterrupt as exc:
            return _interrupted(args, exc)
        except Exception as exc:
            interrupt = _caused_by_interrupt(exc)
            if interrupt is not None:  # Ctrl-C inside an import shows up as another error
                return _interrupted(args, interrupt)
            user = user_code_error(exc)
            if user is None:
                raise           # a bug of kkl-casadi: the traceback is what a report needs
            return _error(str(user))


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises :class:`_Terminated` in the main thread while the command runs (its
    default would end the process at once, leaving the worker processes running)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _interrupted(args, exc: BaseException) -> int:
    from tqdm import tqdm

    for bar in list(getattr(tqdm, "_instances", ())):  # end open bars: the line is ours
        bar.close()
    if isinstance(exc, _Terminated):
        print(f"kkl-casadi: terminated (SIGTERM); {_resume_hint(args)}", file=sys.stderr)
        return EXIT_TERMINATED
    print(f"kkl-casadi: interrupted; {_resume_hint(args)}", file=sys.stderr)
    return EXIT_INTERRUPTED


def _caused_by_interrupt(exc: BaseException) -> KeyboardInterrupt | None:
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _error(message) -> int:
    print(f"kkl-casadi: error: {one_line(message)}", file=sys.stderr)
    return EXIT_USAGE


def _resume_hint(args) -> str:
    if args.cmd == "evaluate":
        return ("the trained models are untouched; run the same command again to redo the "
                "evaluation")
    where = f" in {args.out}" if getattr(args, "out", None) else ""
    return (f"run the same command again to resume from the checkpoints{where} (finished "
            "stages are not redone)")


# --------------------------------------------------------------------------- commands
def _dispatch(args, progress: bool) -> int:

    from . import pipeline
    from .parallel import default_jobs
    from ..device import resolve_device
    from ..storage import check_output_dir, output_dir
    from ..systems import get_system
    from ..weights import plant_weights

    resolve_device(args.device)  # every subcommand: refused before any work or file

    if args.cmd == "run" and args.seeds is not None:
        if args.input is not None:
            raise ConfigError("--input applies to one run; drop --seeds or --input")
        from .sweep import sweep
        out = Path(args.out) if args.out is not None else Path("runs") / (
            f"{str(args.system).replace(':', '_')}_{args.preset}_sweep")
        check_output_dir(out)
        for seed in dict.fromkeys(args.seeds):  # every seed's folder, before the first run
            pipeline.check_run(args.system, preset=args.preset, R=args.R, Q=args.Q, seed=seed,
                               out=out / f"seed_{seed}", device=args.device,
                               compare_R=not args.no_compare_R, warn=False)
        s = sweep(args.system, args.seeds, jobs=1 if args.jobs is None else args.jobs,
                  run_jobs=default_jobs(args.device), backend=args.backend, out=out,
                  preset=args.preset, R=args.R, Q=args.Q, device=args.device,
                  progress=progress, compare_R=not args.no_compare_R)
        sweep_summary(s, args)
        return 0
    if args.cmd == "run":
        m = pipeline.run(args.system, preset=args.preset, R=args.R, Q=args.Q, seed=args.seed,
                         out=args.out, device=args.device, progress=progress,
                         compare_R=not args.no_compare_R, test_input=args.input,
                         jobs=default_jobs(args.device) if args.jobs is None else args.jobs)
        run_summary(m, args)
        return 0
    if args.cmd == "evaluate":
        m = pipeline.evaluate(args.out, device=args.device, progress=progress)
        run_summary(m, args)
        return 0
    if args.cmd == "export":
        from .export import export_run
        res = export_run(args.run_dir, variant=args.variant, out=args.out, c=args.c)
        print(f"wrote {res['out']}: {', '.join(res['files'])}")
        return 0
    if args.cmd == "estimate":
        from .estimate import estimate_file
        rec = estimate_file(args.run_dir, args.data, variant=args.variant, time=args.time,
                            y=args.y, u=args.u, reference=args.reference, window=args.window,
                            out=args.out, x0=args.x0, device=args.device, progress=progress)
        estimate_summary(rec, args)
        return 0
    system = get_system(args.system)
    Q, R = plant_weights(system, args.Q, args.R)
    typed = {k for k in ("Q", "R") if getattr(args, k) is not None}
    if args.cmd == "train-info":
        from ..riccati import train_info_inv
        out = Path(args.out or f"runs/{system.name}_info")
        # refused before any write; the folder is removed again if nothing gets written
        pipeline.check_stage_folder(out, "stage1", system, Q, R, args.preset, args.seed,
                                    typed=typed)
        with output_dir(out), standalone_training():
            _, m = train_info_inv(system, Q, R, preset=args.preset, seed=args.seed, out=out,
                                  device=args.device, progress=progress)
        stage_summary(args, out, m)
        return 0
    from ..riccati import load_info_inv
    from ..kkl import train_observer, train_regression_kkl
    from ..kkl.run import check_provenance
    if args.variant == REGRESS:   # no stage 1: fitted on simulated trajectories
        if args.info is not None:
            raise ConfigError(f"{REGRESS} needs no stage-1 result; drop --info")
        if pipeline.regress_skipped(system):
            raise ConfigError(pipeline.regress_skipped(system))
        out = Path(args.out or f"runs/{system.name}_obs")
        pipeline.check_stage_folder(out, "stage2", system, Q, R, args.preset, args.seed,
                                    typed=typed)
        with output_dir(out), standalone_training():
            _, m = train_regression_kkl(system, preset=args.preset, seed=args.seed, out=out,
                                        progress=progress,
                                        evaluation=pipeline.regress_evaluation(args.preset))
        stage_summary(args, out, m)
        return 0
    if args.info is None:
        raise ConfigError(f"--variant {args.variant} trains on a stage-1 result: give --info "
                          f"DIR (written by `kkl-casadi train-info {args.system}`)")
    info = load_info_inv(args.info)
    check_provenance(info, system, Q, R)  # --info made for this system, Q and R
    out = Path(args.out or f"runs/{system.name}_obs")
    pipeline.check_stage_folder(out, "stage2", system, Q, R, args.preset, args.seed,
                                typed=typed, variant=args.variant, info=info,
                                info_arg=args.info)
    with output_dir(out), standalone_training():
        _, m = train_observer(system, info, Q, R, variant=args.variant, preset=args.preset,
                              seed=args.seed, out=out, device=args.device, progress=progress)
    stage_summary(args, out, m)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
