"""The console of ``kkl-casadi``: what goes to stderr (a start sentence, warnings, and with
``-v`` / ``-vv`` the stages' details; progress bars only on a terminal) and to stdout (the
result tables and where the files are, or ``--json``), and ``--version``."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
from pathlib import Path

__all__ = ["ConsoleFormatter", "MILESTONE_LOGGERS", "VersionAction", "console", "is_terminal",
           "run_summary", "stage_summary", "standalone_training", "sweep_summary", "versions"]


#: the packages ``--version`` names, in the order it prints them
_VERSIONED = ("torch", "casadi", "numpy", "scipy", "control")


def versions() -> dict:
    """kkl-casadi's version and those of its key dependencies and of Python, read from the
    installed distributions (nothing is imported: ``--version`` is quick and loads no torch)."""
    import platform
    from importlib import metadata

    from .._version import __version__

    out = {"kkl_casadi": __version__}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    out["python"] = platform.python_version()
    return out


class VersionAction(argparse.Action):
    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        v = versions()
        deps = ", ".join(f"{k} {v[k]}" for k in (*_VERSIONED, "python"))
        print(f"kkl-casadi {v['kkl_casadi']} ({deps})")
        parser.exit()


def is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


#: loggers whose INFO records are milestones, shown without -v: the start line of a run,
#: the trainings the workers finished, the seeds of a sweep
MILESTONE_LOGGERS = ("kkl_casadi.job.pipeline", "kkl_casadi.job.parallel",
                      "kkl_casadi.job.sweep")
#: chatty libraries kept at INFO under -vv
_QUIET_LIBRARIES = ("matplotlib", "PIL")
#: what a run of each preset is, said at its start
_PRESET_NOTE = {
    "smoke": "untrained: a plumbing check of a minute or two, the numbers mean nothing",
    "quick": "the default: about 10 min for 2 states; --preset smoke is a one-minute "
             "plumbing check",
    "paper": "the paper's budget: about 20 min for 2 states on 2 cores, an hour or more for "
             "3 states; --preset smoke is a one-minute plumbing check",
}


def _start_sentence(record: logging.LogRecord) -> str | None:
    """The start record of :func:`~.pipeline.run` (``"run %s preset=%s seed=%d -> %s"``)
    told as a sentence: the preset, what it costs, where the files go."""
    if (record.name != "kkl_casadi.job.pipeline" or not isinstance(record.args, tuple)
            or len(record.args) != 4 or not str(record.msg).startswith("run %s preset=")):
        return None
    name, preset, seed, out = record.args
    note = _PRESET_NOTE.get(preset)
    return (f"run {name} with preset {preset}" + (f" ({note})" if note else "")
            + f", seed {seed}, into {out}")


class ConsoleFormatter(logging.Formatter):
    """``kkl-casadi: ...`` sentences (``kkl-casadi: warning: ...`` for warnings); with -v the
    time and the logger's name instead, as a log file has them."""

    def __init__(self, detailed: bool):
        super().__init__("%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
        self.detailed = detailed

    def format(self, record: logging.LogRecord) -> str:
        text = _start_sentence(record)
        if text is None or self.detailed:
            text = record.getMessage() if text is None else text
        if record.levelno >= logging.WARNING:
            text = f"{record.levelname.lower()}: {text}"
        if self.detailed:
            text = f"{self.formatTime(record, self.datefmt)} {record.name}: {text}"
        else:
            text = f"kkl-casadi: {text}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


@contextlib.contextmanager
def console(verbose: int, quiet: bool):
    """The command's logging: warnings and the milestones by default, the stages' INFO records
    with ``-v``, DEBUG with ``-vv``, warnings only with ``--quiet``; printed on stderr by
    :class:`ConsoleFormatter` unless the caller configured logging already (then only the
    levels are set).  Levels and handlers are restored afterwards (``main`` may be called
    several times in one process)."""
    root = logging.getLogger()
    if verbose >= 2:
        levels = {"": logging.DEBUG, **{n: logging.INFO for n in _QUIET_LIBRARIES}}
    elif verbose == 1:
        levels = {"": logging.INFO}
    else:  # the milestones' own level: the workers read the root's, and log warnings only
        levels = {"": logging.WARNING,
                  **{n: logging.WARNING if quiet else logging.INFO for n in MILESTONE_LOGGERS}}
    saved = {n: logging.getLogger(n).level for n in levels}
    handler = None
    if not root.handlers:  # what logging.basicConfig would do
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(ConsoleFormatter(detailed=verbose > 0))
        root.addHandler(handler)
    for name, level in levels.items():
        logging.getLogger(name).setLevel(level)
    try:
        yield
    finally:
        for name, level in saved.items():
            logging.getLogger(name).setLevel(level)
        if handler is not None:
            root.removeHandler(handler)


@contextlib.contextmanager
def standalone_training():
    """``train-info`` and ``train-observer`` train on the torch threads of a run's trainings
    (:data:`~.pipeline.TRAIN_THREADS`), in and out of its workers: the same numbers, and the
    same time (torch's default, one thread per core, is many times slower on these small
    networks, more so on a machine whose cores are busy)."""
    from ..device import torch_threads
    from .pipeline import TRAIN_THREADS

    with torch_threads(TRAIN_THREADS):
        yield


def sweep_summary(s: dict, args=None) -> None:
    rows = s.get("per_seed") or []
    out = (Path(rows[0]["dir"]).parent if rows and rows[0].get("dir")
           else Path(getattr(args, "out", None) or "."))
    if getattr(args, "json", False):
        print(json.dumps(dict(s, out=str(out)), indent=2, default=str))
        return
    o = s["over_seeds"]["M_best_over_ekf"]
    print(f"\n{s['system']} ({s['preset']}), seeds {s['seeds']}: best learned (chosen on "
          f"validation) / yardstick, Test-M RMSE")
    def num(v):
        return "-" if v is None else f"{v:.3f}"
    for r in rows:
        v, why = r["M"]["best_over_ekf"], r["M"].get("best_over_ekf_reason")
        print(f"  seed {r['seed']:<6} {r['M']['best_kkl'] or '-':15s} {num(v)}"
              f"  (yardstick {r['M'].get('yardstick', 'ekf')})"
              + (f"  ({why})" if v is None and why else ""))
    if o["median"] is not None:
        print(f"  median {num(o['median'])}  worst {num(o['worst'])}  "
              f"spread {num(o['spread'])}"
              + (f"  ({o['left_out']} seed(s) left out)" if o.get("left_out") else ""))
    print(f"\nreport: {out / 'report.md'}  (figure {out / 'sweep_ratios.png'}, data "
          f"{out / 'summary.json'}; each seed's run in {out / 'seed_<S>'})")


def _run_dir(m: dict, args) -> Path:
    """The folder of a run's files: ``--out``, else the pipeline's default."""
    given = getattr(args, "out", None)
    return Path(given) if given else Path("runs") / f"{m['system']}_{m['preset']}"


def run_summary(m: dict, args=None) -> None:
    """The result table of a run (RMSE per observer and test) and where its files are; with
    ``--json`` the same as JSON."""
    ev = m["evaluation"]
    tests = [t for t in ("M", "W", "N") if t in ev]
    out = _run_dir(m, args)
    figures = list(m.get("figures") or [])
    if getattr(args, "json", False):
        table = {t: {name: {"rmse": r.get("rmse"), "diverged": r.get("diverged")}
                     for name, r in ev[t].items() if isinstance(r, dict) and "rmse" in r}
                 for t in tests}
        print(json.dumps({"system": m["system"], "preset": m["preset"], "seed": m.get("seed"),
                          "out": str(out), "report": str(out / "report.md"),
                          "metrics": str(out / "metrics.json"),
                          "figures": [str(out / f) for f in figures], "rmse": table},
                         indent=2, default=str))
        return
    print(f"\n{m['system']} ({m['preset']}): RMSE in Test " + " / ".join(tests)
          + (" (N: no noise)" if "N" in tests else ""))
    if m["preset"] == "smoke":
        print("  (smoke preset: the models are untrained, a plumbing check; the numbers mean "
              "nothing)")
    width = max([len(n) for n in ev.get("M", {})] + [15])
    for name, r in ev.get("M", {}).items():
        vals = [ev[t].get(name, {}).get("rmse") for t in tests]
        cols = "   ".join("   —  " if v is None else f"{v:.4f}" for v in vals)
        print(f"  {name:{width}s}  {cols}   diverged {r['diverged']}")
    chosen = (ev.get("selection") or {}).get("chosen")
    ys = (ev.get("yardstick") or {}).get("M") or {}
    ratio = ((ys.get("ratios") or {}).get(chosen) or {}).get("ratio")
    if chosen and ys.get("observer"):
        print(f"\nchosen on validation: {chosen}; Test M {chosen} / yardstick "
              f"({ys['observer']}) = " + ("—" if ratio is None else f"{ratio:.3f}"))
    print(f"\nreport:  {out / 'report.md'}  (what the numbers mean)")
    print(f"metrics: {out / 'metrics.json'}")
    if figures:
        import textwrap
        print(f"figures: {out}{os.sep}")
        print(textwrap.fill(", ".join(figures), width=92, initial_indent=" " * 9,
                            subsequent_indent=" " * 9, break_long_words=False,
                            break_on_hyphens=False))


def stage_summary(args, out: Path, m: dict) -> None:
    """What ``train-info`` / ``train-observer`` print: a few lines and where the files are;
    with ``--json`` the metrics themselves."""
    if getattr(args, "json", False):
        print(json.dumps(m, indent=2, default=str))
        return
    out = Path(out)
    smoke = ("\n  (smoke preset: untrained, a plumbing check; the numbers mean nothing)"
             if m.get("preset") == "smoke" else "")

    def num(key, fmt=".3g"):
        v = m.get(key)
        return "—" if not isinstance(v, (int, float)) else format(v, fmt)

    if args.cmd == "train-info":
        from ..riccati.checkpoint import CHECKPOINT_NAME, METRICS_NAME
        print(f"{m.get('system', args.system)} stage 1, preset {m.get('preset')}, seed "
              f"{m.get('seed')}: P̂⁻¹ trained in {num('train_seconds', '.1f')} s "
              f"({m.get('epochs_run')} epochs, {m.get('polish_evals', 0)} polish steps)"
              + smoke)
        print(f"  PDRE residual {num('pdre_residual_rel')} (relative, held-out samples); "
              f"eigenvalues of P̂⁻¹ on the domain in [{num('lambda_min_pinv')}, "
              f"{num('lambda_max_pinv')}]")
        if isinstance(m.get("equilibrium_are_rel_err"), (int, float)):
            print(f"  at the equilibrium: {num('equilibrium_are_rel_err')} relative to the "
                  "ARE solution")
        print(f"wrote {out}{os.sep}: {CHECKPOINT_NAME}, {METRICS_NAME} (every metric; "
              "--json prints it)")
        print(f"next:  kkl-casadi train-observer {args.system} --info {out} --preset "
              f"{args.preset}")
        return
    from ..kkl.checkpoint import observer_path, stage2_json_path
    variant = m.get("variant", args.variant)
    if variant == "kkl_regress":
        lam = m.get("eigenvalues") or [float("nan")]
        fit = m.get("fit") or {}
        print(f"{args.system} kkl_regress, preset {m.get('preset')}, seed {args.seed}: fitted "
              f"in {num('train_seconds', '.1f')} s; filter rates {min(lam):.3g} to "
              f"{max(lam):.3g} /s (bank {int(m.get('chosen', 0)) + 1} of "
              f"{len(m.get('candidates') or [])}, lowest Test-M RMSE on validation "
              f"trajectories; output rate ω = {num('omega')} /s)" + smoke)
        tau = fit.get("tau_rms")
        print("  held-out RMS error of τ̂: "
              + ("—" if not isinstance(tau, (int, float)) else format(tau, ".3g")))
        print(f"wrote {out}{os.sep}: {observer_path(out, variant).name}, "
              f"{stage2_json_path(out, variant).name} (every metric; --json prints it)")
        print(f"load:  kkl_casadi.load_observer('{observer_path(out, variant)}', system)")
        return
    lm = (f", {m.get('lm_accepted')} of {m.get('lm_steps')} LM steps accepted"
          if m.get("lm_steps") else "")
    print(f"{args.system} stage 2 {variant}, preset {m.get('preset')}, seed {args.seed}: "
          f"trained in {num('train_seconds', '.1f')} s ({m.get('iters')} iterations{lm})"
          + smoke)
    print(f"  validation losses: l_pde {num('l_pde')}, l_inv {num('l_inv')}, l_opt "
          f"{num('l_opt')} ({num('l_opt_rel')} relative)")
    print(f"wrote {out}{os.sep}: {observer_path(out, variant).name}, "
          f"{stage2_json_path(out, variant).name} (every metric; --json prints it)")
    print(f"load:  kkl_casadi.load_observer('{observer_path(out, variant)}', system)")


def estimate_summary(rec: dict, args=None) -> None:
    """What ``kkl-casadi estimate`` prints: the RMSE table against the recorded references
    and where the files are; with ``--json`` estimate.json itself."""
    if getattr(args, "json", False):
        print(json.dumps(rec, indent=2, default=str))
        return
    out = Path(rec["out"])
    print(f"{rec['system']} on {Path(rec['data']).name}: {rec['n_samples']} samples, "
          f"t from {rec['time'][0]:.4g} to {rec['time'][1]:.4g} s")
    refs = rec.get("references") or []
    if rec.get("rmse") and refs:
        w = rec["window"]
        print(f"RMSE over t in [{w[0]:.4g}, {w[1]:.4g}] s"
              + (f" ({', '.join(rec['periodic'])} modulo 2π)" if rec.get("periodic") else ""))
        width = max([len(o) for o in rec["observers"]] + [12])
        print(f"  {'':{width}s}  " + "  ".join(f"{r:>10s}" for r in refs))
        for obs in rec["observers"]:
            vals = [rec["rmse"][obs][r] for r in refs]
            print(f"  {obs:{width}s}  " + "  ".join(
                f"{'diverged':>10s}" if v is None else f"{v:10.4g}" for v in vals))
    else:
        print("no reference column: estimates only (name recorded states with --reference "
              "to score them)")
    print(f"wrote {out}{os.sep}: estimates.csv, estimate.json, estimate.png, report.md")
