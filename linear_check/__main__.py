"""``python -m linear_check SYSTEM.json [SYSTEM.json ...] [--json] [--seed N]``.

Checks each file with :func:`linear_check.check` (keys of a SYSTEM.json: see
:mod:`linear_check.system_file`).

Output
    Default: for each file a human-readable report that opens with the file name, its
    ``name`` and ``description`` and, for a file with ``"expect": "fail"``, the reason it is
    expected to fail; the report ends with the verdict (``ALL CHECKS PASSED``, ``FAILED: ...``,
    ``FAILED AS EXPECTED (...)``, ``UNEXPECTED PASS: ...`` or
    ``FAILED DIFFERENTLY THAN EXPECTED: ...``). With several files a summary line per file
    follows.

    ``--json`` with one file: one JSON object with the keys S, P, K, T, F, G, checks
    (``{name: {value, tol, passed}}``) and passed, plus extras (tau, Psi, Sigma, poles, mode,
    diagnostics); a file that declares ``"expect"`` adds expect, expect_reason, expect_failed
    and as_expected. Nothing is printed on stdout for a file that cannot be checked.

    ``--json`` with several files: one JSON list, one such object per file in the order given,
    each with an added ``file`` key (the path as given) and ``as_expected``; a file that
    cannot be checked gives ``{"file", "error": {"type", "message"}, "passed": false,
    "as_expected": false}``.

Exit status
    0   every file was checked and met its expectation: every check passed, or, for a file
        with ``"expect": "fail"``, some check failed (exactly those of ``expect_failed``
        when the file lists them). For files that declare no ``expect``, as every user file
        may, this is "0 iff every check passed".
    1   some file did not meet its expectation (and every file could be checked).
    2   some file could not be checked: unreadable, bad input or an unsolvable problem (the
        typed error on stderr, ``linear_check: error: FILE: Class: message``); the other files
        are still checked and reported. Also for bad command-line usage.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass

from .checks import LinearCheckResult, check
from .errors import LinearCheckError
from .system_file import Outcome, SystemFile, read_system

EPILOG = """\
SYSTEM.json keys: A, C, Q, R (required; nested lists, a number as Q or R means that multiple of
the identity); optional T (matched observer's immersion) or F (latent dynamics to test), G,
tau, nz, seed; name and description (printed in the report's header); expect ("pass", the
default, or "fail"), expect_reason (required with "fail": why the checks fail) and
expect_failed (list of the checks that must fail).

--json: one file gives one JSON object with keys S, P, K, T, F, G, checks {name: {value, tol,
passed}}, passed (plus extras; expect, expect_reason, expect_failed and as_expected when the
file declares "expect"); several files give a JSON list of these objects, each with an added
"file" and "as_expected" key (a file that cannot be checked: {"file", "error": {"type",
"message"}, "passed": false, "as_expected": false}).

exit status:
  0  every file met its expectation: all its checks passed or, with "expect": "fail", some
     check failed (exactly those of "expect_failed" when given); for files without "expect"
     this means every check passed
  1  some file did not meet its expectation
  2  some file could not be checked (typed error on stderr; the others are still reported),
     or bad usage
"""


@dataclass
class _Run:
    """One file's run: the parsed file, the result and its outcome, or the error."""

    path: str
    system: SystemFile | None = None
    result: LinearCheckResult | None = None
    outcome: Outcome | None = None
    error: LinearCheckError | None = None

    def as_dict(self, several: bool) -> dict:
        """The JSON object of this file (with ``file`` and ``as_expected`` if ``several``)."""
        if self.error is not None:
            return {"file": self.path, "error": {"type": self.error.__class__.__name__,
                                                 "message": str(self.error)},
                    "passed": False, "as_expected": False}
        out = self.system.annotate(self.result.to_dict(), self.outcome)
        if several:
            out = {"file": self.path, **out, "as_expected": self.outcome.as_expected}
        return out


def _run(path: str, seed: int | None) -> _Run:
    """Read and check one file; a typed error is kept and printed on stderr."""
    run = _Run(path)
    try:
        run.system = read_system(path)
        kw = dict(run.system.kwargs)
        if seed is not None:
            kw["seed"] = seed
        run.result = check(**kw)
        run.outcome = run.system.judge(run.result)
    except LinearCheckError as exc:
        run.error = exc
        msg = str(exc)
        where = "" if path in msg else f"{path}: "
        print(f"linear_check: error: {where}{exc.__class__.__name__}: {msg}", file=sys.stderr)
    return run


def exit_status(runs: list[_Run]) -> int:
    """2 if a file could not be checked, else 1 if one missed its expectation, else 0."""
    if any(r.error is not None for r in runs):
        return 2
    return 0 if all(r.outcome.as_expected for r in runs) else 1


def _summary(runs: list[_Run], status: int) -> str:
    """The closing lines of a several-file report: counts, then one verdict per file."""
    w = max(len(r.path) for r in runs)
    counts: dict[str, int] = {}
    lines = []
    for r in runs:
        if r.error is not None:
            kind, detail, ok = "error", f"error ({r.error.__class__.__name__})", False
        else:
            kind = detail = r.outcome.verdict
            ok = r.outcome.as_expected
        counts[kind] = counts.get(kind, 0) + 1
        lines.append(f"  [{'ok' if ok else 'NOT OK'}] {r.path:<{w}}  {detail}")
    order = ["passed", "failed as expected", "failed", "passed unexpectedly",
             "failed differently than expected", "error"]
    tally = ", ".join(f"{counts[k]} {k}" for k in order if k in counts)
    return "\n".join([f"summary: {len(runs)} files: {tally}; exit status {status}"] + lines)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status (see the module docstring)."""
    ap = argparse.ArgumentParser(
        prog="python -m linear_check",
        description="Verify the closed-form linear KKL / Riccati identities (filter ARE,\n"
                    "information form, optimal gain, Sylvester equation, observer covariance)\n"
                    "for each plant given as a SYSTEM.json file.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("systems", nargs="+", metavar="SYSTEM.json",
                    help="one or more system files, checked in the order given "
                         "(e.g. linear_check/examples/*.json)")
    ap.add_argument("--json", action="store_true",
                    help="print JSON instead of the human-readable report: one object for one "
                         "file, a list of objects for several (default: off)")
    ap.add_argument("--seed", type=int, default=None,
                    help="seed of the random T / G, for every file (default: each file's "
                         "'seed' key, else 0)")
    args = ap.parse_args(argv)
    several = len(args.systems) > 1
    runs = []
    for i, path in enumerate(args.systems):
        run = _run(path, args.seed)
        runs.append(run)
        if args.json or (run.error is not None and not several):
            continue
        if i:
            print()
        if run.error is not None:
            print(run.system.header() if run.system is not None else f"file:        {path}")
            print(f"ERROR: {run.error.__class__.__name__}: {run.error}")
            continue
        print(run.system.header())
        print()
        print(run.result.report())
        if run.system.expect == "fail":
            print(run.outcome.message)
    status = exit_status(runs)
    if args.json:
        if several:
            print(json.dumps([r.as_dict(True) for r in runs], allow_nan=True))
        elif runs[0].error is None:
            print(json.dumps(runs[0].as_dict(False), allow_nan=True))
    elif several:
        print()
        print(_summary(runs, status))
    return status


if __name__ == "__main__":
    sys.exit(main())
