r"""SYSTEM.json files: the plant and observer given to :func:`linear_check.check`, what the
file is, and what its outcome is expected to be.

A SYSTEM.json holds one JSON object:

==================  ========================================================================
key                 meaning
==================  ========================================================================
``A, C, Q, R``      required: plant ``x' = A x + w, y = C x + v`` and the noise weights
``T`` or ``F``      optional: immersion of a matched observer, or latent dynamics to test
``G, tau``          optional: output injection (with ``F``), left inverse of ``T``
``nz, seed``        optional: latent dimension / seed of the default random ``T`` or ``G``
``name``            optional string: a short title, printed in the report's header
``description``     optional string: one sentence on what the file checks, printed likewise
``expect``          optional, ``"pass"`` (default) or ``"fail"``: the expected outcome
``expect_reason``   string, required with ``"expect": "fail"``: why the checks fail
``expect_failed``   optional with ``"expect": "fail"``: list of the check names that must
                    fail; then the file fails *as expected* only when exactly these fail
==================  ========================================================================

Matrices are nested lists (``[[1.0, 0.0]]`` for a row, ``[[1.0], [2.0]]`` for a column); a
number as ``Q`` or ``R`` means that multiple of the identity.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .checks import CHECK_NAMES, LinearCheckResult
from .errors import SystemFileError

#: keys handed to :func:`linear_check.check`.
CHECK_KEYS = ("A", "C", "Q", "R", "T", "F", "G", "tau", "nz", "seed")
#: keys that describe the file and its expected outcome.
META_KEYS = ("name", "description", "expect", "expect_reason", "expect_failed")
EXPECT_VALUES = ("pass", "fail")


@dataclass(frozen=True)
class Outcome:
    """How a check result compares with what its file expects.

    Attributes
    ----------
    as_expected : bool
        ``"expect": "pass"``: every check passed. ``"expect": "fail"``: some check failed
        (exactly ``expect_failed`` when given).
    verdict : str
        ``'passed'``, ``'failed'``, ``'failed as expected'``, ``'passed unexpectedly'`` or
        ``'failed differently than expected'``.
    message : str
        One line for the report.
    """

    as_expected: bool
    verdict: str
    message: str


@dataclass(frozen=True)
class SystemFile:
    """A parsed SYSTEM.json: ``kwargs`` for :func:`linear_check.check` plus its description
    and expected outcome (see the module docstring for the keys)."""

    path: str
    kwargs: dict
    name: str | None = None
    description: str | None = None
    expect: str = "pass"
    expect_reason: str | None = None
    expect_failed: tuple[str, ...] | None = None
    declares_expect: bool = False

    def judge(self, result: LinearCheckResult) -> Outcome:
        """Compare ``result`` with the expected outcome."""
        failed = result.failed
        if self.expect == "pass":
            if not failed:
                return Outcome(True, "passed", f"all {len(result.checks)} checks passed")
            return Outcome(False, "failed", f"FAILED: {', '.join(failed)}")
        if not failed:
            return Outcome(False, "passed unexpectedly",
                           f"UNEXPECTED PASS: every check passed, but this file is expected to "
                           f"fail ({self.expect_reason})")
        if self.expect_failed is not None and set(failed) != set(self.expect_failed):
            return Outcome(False, "failed differently than expected",
                           f"FAILED DIFFERENTLY THAN EXPECTED: failed {', '.join(failed)}; "
                           f"expected exactly {', '.join(self.expect_failed)}")
        which = ("exactly the checks listed in expect_failed" if self.expect_failed is not None
                 else "this file expects some check to fail")
        return Outcome(True, "failed as expected",
                       f"FAILED AS EXPECTED: {which}; the exit status counts this file as ok")

    def header(self) -> str:
        """The lines that open the file's report: file name, name, description, expectation."""
        lines = [f"file:        {self.path}"]
        if self.name:
            lines.append(f"name:        {self.name}")
        if self.description:
            lines.append(f"description: {self.description}")
        if self.expect == "fail":
            lines.append(f"expect:      FAIL, on purpose: {self.expect_reason}")
            if self.expect_failed is not None:
                lines.append(f"             checks that must fail: {', '.join(self.expect_failed)}")
        return "\n".join(lines)

    def annotate(self, out: dict[str, Any], outcome: Outcome) -> dict[str, Any]:
        """Add ``expect``, ``expect_reason``, ``expect_failed`` (when given) and ``as_expected``
        to a result's ``to_dict()`` if the file declares ``"expect"``; return ``out``."""
        if self.declares_expect:
            out["expect"] = self.expect
            if self.expect_reason is not None:
                out["expect_reason"] = self.expect_reason
            if self.expect_failed is not None:
                out["expect_failed"] = list(self.expect_failed)
            out["as_expected"] = outcome.as_expected
        return out


def _string(data: dict, key: str, path: Path) -> str | None:
    if key not in data:
        return None
    v = data[key]
    if not isinstance(v, str) or not v.strip():
        raise SystemFileError(f'{path}: "{key}" must be a non-empty string, got {v!r}')
    return v.strip()


def read_system(path) -> SystemFile:
    """Read and validate a SYSTEM.json (keys in the module docstring).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    SystemFile

    Raises
    ------
    SystemFileError
        The file is missing, not JSON, lacks A/C/Q/R, has unknown keys, or its description /
        expectation keys are malformed.
    """
    shown = str(path)
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise SystemFileError(f"no such SYSTEM.json file: {path}") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SystemFileError(f"{path} is not readable JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise SystemFileError(f"{path} must hold a JSON object with keys A, C, Q, R")
    missing = [k for k in ("A", "C", "Q", "R") if k not in data]
    if missing:
        raise SystemFileError(f"{path} lacks the key(s) {missing} (need A, C, Q, R)")
    allowed = set(CHECK_KEYS) | set(META_KEYS)
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SystemFileError(f"{path} has unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    if "T" in data and "F" in data:
        raise SystemFileError(f"{path}: give T or F, not both")
    kw = {k: data[k] for k in ("A", "C", "Q", "R", "T", "F", "G", "tau") if k in data}
    for k in ("nz", "seed"):
        if k in data:
            v = data[k]
            if isinstance(v, bool) or not (isinstance(v, int)
                                           or isinstance(v, float) and v.is_integer()):
                raise SystemFileError(f'{path}: "{k}" must be an integer, got {v!r}')
            kw[k] = int(v)
    expect = data.get("expect", "pass")
    if expect not in EXPECT_VALUES:
        raise SystemFileError(f'{path}: "expect" must be "pass" or "fail", got {expect!r}')
    reason = _string(data, "expect_reason", path)
    failed = data.get("expect_failed")
    if expect == "pass" and (reason is not None or failed is not None):
        raise SystemFileError(f'{path}: "expect_reason" and "expect_failed" only go with '
                              '"expect": "fail"')
    if expect == "fail" and reason is None:
        raise SystemFileError(f'{path}: "expect": "fail" needs "expect_reason", a sentence '
                              "saying why the checks fail")
    if failed is not None:
        if (not isinstance(failed, list) or not failed
                or not all(isinstance(n, str) for n in failed)):
            raise SystemFileError(f'{path}: "expect_failed" must be a non-empty list of check '
                                  f"names, got {failed!r}")
        bad = [n for n in failed if n not in CHECK_NAMES]
        if bad:
            raise SystemFileError(f'{path}: "expect_failed" names unknown check(s) {bad}; '
                                  f"known: {list(CHECK_NAMES)}")
        if len(set(failed)) != len(failed):
            raise SystemFileError(f'{path}: "expect_failed" lists a check twice: {failed}')
        failed = tuple(failed)
    return SystemFile(path=shown, kwargs=kw, name=_string(data, "name", path),
                      description=_string(data, "description", path), expect=expect,
                      expect_reason=reason, expect_failed=failed,
                      declares_expect="expect" in data)


def load_system(path) -> dict:
    """Read a SYSTEM.json into a dict of keyword arguments for :func:`linear_check.check`
    (``read_system(path).kwargs``; the description and expectation keys are validated and
    left out).

    Raises
    ------
    SystemFileError
    """
    return read_system(path).kwargs
