"""``python -m linear_check SYSTEM.json [--json]``.

Prints a human-readable report (default) or one JSON object (``--json``: keys S, P, K, T, F,
G, checks {name: {value, tol, passed}}, passed, plus extras). Exit status 0 iff every check
passed, 1 if a check failed, 2 on bad input (message on stderr).
"""

from __future__ import annotations

import argparse
import json
import sys

from .checks import check, load_system
from .errors import LinearCheckError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m linear_check",
        description="Verify the closed-form linear KKL / Riccati identities for a plant given "
                    "as JSON (keys A, C, Q, R; optional T or F, G, tau, nz, seed).")
    ap.add_argument("system", help="SYSTEM.json")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seed", type=int, default=None, help="seed of the random T / G "
                    "(overrides the file's 'seed')")
    args = ap.parse_args(argv)
    try:
        kw = load_system(args.system)
        if args.seed is not None:
            kw["seed"] = args.seed
        res = check(**kw)
    except LinearCheckError as exc:
        print(f"linear_check: error: {exc.__class__.__name__}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res.to_dict(), allow_nan=True))
    else:
        print(res.report())
    return 0 if res.passed else 1


if __name__ == "__main__":
    sys.exit(main())
