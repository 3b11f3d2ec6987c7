"""Symbolic stage: a nonlinear system ẋ = f(x), y = h(x) written in CasADi SX.

From ``f`` and ``h`` the :class:`SymbolicSystem` derives, as ``casadi.Function`` s of ``x``:
``A(x) = ∂f/∂x`` and ``C(x) = ∂h/∂x`` (dense), Lie derivatives ``L_f^k h``, the Lie derivative
along f of a matrix field (the ``L_f P`` term of eq:PDRE), the observability map and its
Jacobian, equilibria and linearizations.  :meth:`SymbolicSystem.to_torch` exports ``f, h, A, C``
to torch modules (:func:`kkl_casadi.to_torch`).
"""

from __future__ import annotations

import hashlib
import logging
import warnings
from dataclasses import dataclass
import casadi as ca
import numpy as np
from torch import nn

from ..errors import ConfigError, SystemDefinitionError
from ..casadi_to_torch import to_torch
from ..options import (STAGE1_PRESETS, STAGE2_PRESETS, resolve_stage1_options,
                       resolve_stage2_options)
from ..weights import check_weights
from ..options.protocol import check_plant_protocol

__all__ = ["ObservabilityCheck", "SymbolicSystem", "TorchSystem", "is_detectable"]

log = logging.getLogger(__name__)


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(a):g}" for a in np.asarray(v).reshape(-1)) + "]"


def _intervals(lo, hi, sym: str) -> str:
    return ", ".join(f"{sym}{i + 1} in [{float(a):g}, {float(b):g}]"
                     for i, (a, b) in enumerate(zip(lo, hi)))


def _read_box(box, what: str, n: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` of a box written as ``(lower, upper)`` (two sequences of length
    ``n``), as ``dict(lower=..., upper=...)``, or as a pair of 1-D NumPy arrays (what
    ``system.domain`` holds).

    A box written as per-state pairs ``[(lo1, hi1), (lo2, hi2), ...]`` (shape ``(n, 2)``) is
    refused when ``n != 2``.  For ``n == 2`` a 2 × 2 table of plain numbers reads both ways:
    it is taken as ``(lower, upper)``; when the per-state reading is also a valid box a
    warning (logged, and a ``UserWarning``) names both readings and the ``dict`` form that
    says which one is meant; when only the per-state reading is a box the error says so.
    """
    sym = "u" if what == "input_domain" else "x"
    example = (f"{what}=([{', '.join(f'lo{i + 1}' for i in range(n))}], "
               f"[{', '.join(f'hi{i + 1}' for i in range(n))}])")
    if isinstance(box, dict):
        if set(box) != {"lower", "upper"}:
            raise SystemDefinitionError(f"{what} as a dict needs exactly the keys 'lower' and "
                                        f"'upper', got {sorted(map(str, box))}")
        box = (box["lower"], box["upper"])
        table = None
    else:
        arrays = (isinstance(box, (tuple, list)) and len(box) == 2
                  and all(isinstance(b, np.ndarray) for b in box))
        try:
            table = None if arrays else np.asarray(box, dtype=float)
        except (TypeError, ValueError):
            table = None
        if table is not None and table.ndim != 2:
            table = None
    if table is not None and table.shape == (n, 2) and n != 2:
        pairs = "a per-state (lo, hi) pair" if n == 1 else f"{n} per-state (lo, hi) pairs"
        raise SystemDefinitionError(
            f"{what} is written as {pairs} (shape ({n}, 2)); write it as "
            f"{what}=(lower, upper), e.g. {example}: here {what}=({_fmt(table[:, 0])}, "
            f"{_fmt(table[:, 1])})")
    if table is not None and table.shape == (2, 2) and n == 2 and np.all(np.isfinite(table)):
        rows = bool(np.all(table[0] < table[1]))       # (lower, upper): the reading used
        cols = bool(np.all(table[:, 0] < table[:, 1]))  # per-state (lo, hi) pairs
        lo_r, hi_r, lo_c, hi_c = table[0], table[1], table[:, 0], table[:, 1]
        if cols and not rows:
            raise SystemDefinitionError(
                f"{what} [{_fmt(lo_r)}, {_fmt(hi_r)}] read as (lower, upper) is not a box "
                f"(need lower < upper in every component); if these are per-state (lo, hi) "
                f"pairs "
                f"({_intervals(lo_c, hi_c, sym)}), write {what}=({_fmt(lo_c)}, {_fmt(hi_c)})")
        if cols and rows:
            kind = "input" if sym == "u" else "state"
            msg = (f"{name}: {what} [{_fmt(lo_r)}, {_fmt(hi_r)}] of a 2-{kind} system reads "
                   f"two ways: as (lower, upper), the reading used, "
                   f"{_intervals(lo_r, hi_r, sym)}; as per-state (lo, hi) pairs, "
                   f"{_intervals(lo_c, hi_c, sym)}; say which: {what}=dict(lower={_fmt(lo_r)}, "
                   f"upper={_fmt(hi_r)}) (the reading used) or {what}=dict(lower="
                   f"{_fmt(lo_c)}, upper={_fmt(hi_c)}) (per-state pairs)")
            log.warning("%s", msg)
            warnings.warn(msg, UserWarning, stacklevel=4)
    try:
        lo, hi = box
        lo = np.asarray(lo, dtype=float).reshape(-1)
        hi = np.asarray(hi, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise SystemDefinitionError(f"{what} must be a (lower, upper) pair of sequences of "
                                    f"length {n}, e.g. {example}") from exc
    return lo, hi


def _as_sx(expr, what: str) -> ca.SX:
    if isinstance(expr, (list, tuple)):
        try:
            expr = ca.vertcat(*expr)
        except Exception as exc:  # noqa: BLE001
            raise SystemDefinitionError(f"{what}: cannot stack {expr!r} into a column") from exc
    if isinstance(expr, (int, float, np.ndarray, ca.DM)):
        expr = ca.SX(ca.DM(expr))
    if isinstance(expr, ca.MX):
        raise SystemDefinitionError(f"{what} is an MX expression; write the model with "
                                    "casadi.SX symbols (SX.sym)")
    if not isinstance(expr, ca.SX):
        raise SystemDefinitionError(f"{what} must be a casadi.SX expression, got "
                                    f"{type(expr).__name__}")
    return expr


def _check_free(expr: ca.SX, x: ca.SX, what: str, u: ca.SX | None = None) -> None:
    names = {str(s) for s in ca.symvar(x)}
    if u is not None:
        names |= {str(s) for s in ca.symvar(u)}
    free = [str(s) for s in ca.symvar(expr) if str(s) not in names]
    if free:
        known = "state or input components" if u is not None else "state components"
        hint = ("substitute numeric values for parameters, make them states, or declare known "
                "inputs with u=" if u is None else
                "substitute numeric values for parameters (or make them states or inputs)")
        raise SystemDefinitionError(f"{what} depends on symbols {free} that are not {known}; "
                                    f"{hint}")


def is_detectable(A0: np.ndarray, C0: np.ndarray) -> tuple[bool, str]:
    """PBH test: ``(A0, C0)`` is detectable iff ``rank [λI − A0; C0] = n`` for Re λ ≥ 0.

    The one detectability test of the project (:func:`linear_check.riccati.check_detectable`,
    relative threshold ``linear_check.riccati.PBH_RTOL``).

    Returns
    -------
    detectable : bool
    reason : str
        Empty when detectable, otherwise names the undetectable eigenvalue(s).
    """
    from linear_check import NotDetectableError
    from linear_check.riccati import check_detectable

    try:
        check_detectable(np.atleast_2d(np.asarray(A0, float)), np.atleast_2d(np.asarray(C0, float)))
    except NotDetectableError as exc:
        return False, str(exc)
    return True, ""


@dataclass(frozen=True)
class ObservabilityCheck:
    """Result of :meth:`SymbolicSystem.check_observability` (the rank test at sampled points).

    Attributes
    ----------
    n_points : int
        Sampled states of the domain.
    order : int
        Highest Lie derivative in the observability map ``O = [h; L_f h; ...; L_f^order h]``.
    rank_min, rank_max : int
        Smallest and largest numerical rank of ``∂O/∂x`` over the points.
    full_rank_share : float
        Share of the points where ``rank ∂O/∂x = nx``.
    sigma_ratio_min, sigma_ratio_median : float
        ``σ_min / σ_max`` of ``∂O/∂x · diag(w)`` (``w`` the domain half-widths, so the ratio
        does not depend on the units of x) over the points: near 0 means that some direction
        of the state is nearly invisible in y and its first derivatives.
    warnings : tuple of str
        Weak observability (full rank on part of the domain only, or a small ratio); shown in
        the report.
    """

    n_points: int
    order: int
    rank_min: int
    rank_max: int
    full_rank_share: float
    sigma_ratio_min: float
    sigma_ratio_median: float
    warnings: tuple[str, ...]

    def to_dict(self) -> dict:
        return {"n_points": self.n_points, "order": self.order, "rank_min": self.rank_min,
                "rank_max": self.rank_max, "full_rank_share": self.full_rank_share,
                "sigma_ratio_min": self.sigma_ratio_min,
                "sigma_ratio_median": self.sigma_ratio_median, "warnings": list(self.warnings)}


#: relative singular-value threshold of the numerical rank of ∂O/∂x
OBS_RANK_RTOL = 1e-9
#: σ_min/σ_max of the scaled ∂O/∂x below which a system is reported as weakly observable
OBS_WEAK_RATIO = 1e-4


class _Matrix(nn.Module):
    """An exported ``(n, m)`` Jacobian as ``(..., n, m)`` also when ``m = 1`` (the exporter
    maps a one-column CasADi matrix to a vector ``(..., n)``)."""

    def __init__(self, mod: nn.Module, m: int):
        super().__init__()
        self.mod, self.m = mod, int(m)

    def forward(self, *args):
        out = self.mod(*args)
        return out.unsqueeze(-1) if self.m == 1 else out


@dataclass
class TorchSystem:
    """The exported torch modules of a :class:`SymbolicSystem`.

    ``f(x) (..., nx)``, ``h(x) (..., ny)``, ``A(x) (..., nx, nx)``, ``C(x) (..., ny, nx)``; for a
    system with known inputs (``nu > 0``) every module takes ``(x, u)``, ``u (..., nu)``, and
    ``B(x, u) = ∂f/∂u (..., nx, nu)`` is exported too.
    """
    f: nn.Module
    h: nn.Module
    A: nn.Module
    C: nn.Module
    nx: int
    ny: int
    name: str
    nu: int = 0
    B: nn.Module | None = None


def _names(names, n: int, prefix: str, what: str) -> tuple[str, ...]:
    """``n`` distinct identifiers (default ``prefix1 … prefix<n>``), checked."""
    if names is None:
        return tuple(f"{prefix}{i + 1}" for i in range(n))
    if isinstance(names, str) or not all(isinstance(v, str) for v in names):
        raise SystemDefinitionError(f"{what} must be a sequence of {n} strings, got {names!r}")
    names = tuple(names)
    if len(names) != n:
        raise SystemDefinitionError(f"{what} must name {n} entries, got {len(names)}: "
                                    f"{list(names)}")
    bad = [v for v in names if not v.isidentifier()]
    if bad:
        raise SystemDefinitionError(f"{what}: {bad} are not identifiers (letters, digits and "
                                    "_, not starting with a digit)")
    if len(set(names)) != n:
        raise SystemDefinitionError(f"{what} must be distinct, got {list(names)}")
    return names


class SymbolicSystem:
    """A nonlinear system ``ẋ = f(x), y = h(x)`` on a box domain, in CasADi SX — or, with known
    inputs, ``ẋ = f(x, u), y = h(x, u)``.

    Parameters
    ----------
    x : casadi.SX
        Dense column of ``nx`` distinct symbols.
    f : casadi.SX
        Drift, ``nx`` entries depending on ``x`` (and ``u``) only.
    h : casadi.SX
        Output map, ``ny ≥ 1`` entries depending on ``x`` (and ``u``) only.
    u : casadi.SX, optional
        Dense column of ``nu`` distinct symbols (not in ``x``): the known input.  Then
        ``input_domain`` is required and ``f``, ``h``, ``A``, ``C`` are Functions of ``(x, u)``,
        ``B = ∂f/∂u`` and ``D = ∂h/∂u`` are added.
    input_domain : (lower, upper), optional
        Box ``U`` of the inputs (length ``nu``): where inputs are sampled for training and
        where a test signal must stay.
    test_input : signal, optional
        The system's default test signal (an object with ``sample(system, n_traj, n_steps,
        dt, seed=...)`` and ``to_dict()``, e.g. :class:`~kkl_casadi.evaluation.inputs.
        Multisine`); default ``Multisine()``.  ``run --input`` overrides it.
    domain : (lower, upper)
        Box ``X`` (the paper's compact set), sequences of length ``nx`` with lower < upper:
        ``domain=([lo1, lo2, lo3], [hi1, hi2, hi3])``, or ``dict(lower=..., upper=...)``.
        Per-state pairs ``[(lo1, hi1), (lo2, hi2), ...]`` are refused; on a 2-state system,
        where a 2 × 2 table reads both ways, it is taken as ``(lower, upper)``, with a
        warning when the other reading is a box too (write the ``dict`` form, or a pair of
        NumPy arrays, to say which is meant).  The same holds for ``init_box`` and
        ``input_domain``.
    name : str
        A short identifier (used in file names and metrics).
    init_box : (lower, upper), optional
        Box of initial states for evaluation; default: the domain shrunk by 0.8 about its centre.
    weights : dict, optional
        The plant's default weights ``{"Q": ..., "R": ...}`` (either may be left out; a
        scalar means a multiple of the identity), used by :func:`kkl_casadi.run` and the CLI
        when the user gives none; else ``Q = I``, ``R = 1``.  For a plant whose scale makes
        the unit weights a poor filter design (Lorenz, in the catalogue).
    stage2_options : dict, optional
        The plant's defaults for stage-2 options (:data:`kkl_casadi.options.STAGE2_PRESETS`),
        applied over every preset's values and under a caller's ``options``: e.g.
        ``{"traj_fraction": 0.5}`` for a plant whose trajectories fill a small part of the
        domain (Rössler, Duffing in the catalogue).  Recorded in each stage-2 checkpoint.
    stage1_options : dict, optional
        The same for stage 1 (:data:`kkl_casadi.options.STAGE1_PRESETS`), under the caller's
        ``options`` of :func:`~kkl_casadi.riccati.train_info_inv` (Rössler in the catalogue).
    state_names, output_names, input_names : sequence of str, optional
        Identifiers of the states, outputs and inputs (one per entry, distinct): the column
        names of recorded data and of estimated signals.  Default ``x1 … x_nx``, ``y1 …``,
        ``u1 …``.
    periodic : sequence of str, optional
        The states that are angles, of period 2π (names from ``state_names``): their errors
        are taken modulo 2π, and a measured angle that a recording wraps at ±π is unwrapped
        online, each sample moved by the multiple of 2π nearest the one before it
        (:func:`kkl_casadi.estimate`).  Default none.
    guess : sequence of nx numbers, optional
        The initial guess x̂₀ for recorded data (:func:`kkl_casadi.estimate`) of the states the
        output does not measure directly: the plant's rest, for instance (the Qube-Servo 2:
        the pendulum hanging, velocities 0).  Default the centre of ``init_box``.
    protocol : dict, optional
        The plant's own evaluation settings, over the standard protocol's
        (:class:`~kkl_casadi.evaluation.protocol.Protocol`): ``dt``, ``horizon``,
        ``t_window``, ``sigma_v``, ``sigma_w`` (the noise levels of Test M and Test W),
        ``threshold``, ``div_bound``, ``plant_substeps``; what :func:`kkl_casadi.run`
        evaluates with (a hardware plant sampled at its own rate, with its sensors' noise).

    Attributes
    ----------
    nx, ny, nu, name, domain, init_box, input_domain, test_input
    state_names, output_names, input_names : tuple of str
    periodic : tuple of int
        Indices of the periodic states.
    guess : (nx,) ndarray
        The default initial guess for recorded data.
    protocol : dict
        The plant's own protocol settings (empty for the standard protocol).
    weights : dict
        ``{"Q": (nx, nx) array, "R": (ny, ny) array}``: the default weights, checked.
    stage2_options, stage1_options : dict
        The plant's stage-2 and stage-1 defaults (empty unless given).
    f, h, A, C : casadi.Function
        ``f(x)``, ``h(x)``, ``A(x) = ∂f/∂x`` and ``C(x) = ∂h/∂x`` (dense outputs); of
        ``(x, u)`` when the system has inputs.
    B, D : casadi.Function or None
        ``B(x, u) = ∂f/∂u``, ``D(x, u) = ∂h/∂u`` (None without inputs).
    x, u, f_expr, h_expr : casadi.SX
        The symbolic state, input (None without inputs) and expressions.
    """

    def __init__(self, x, f, h, *, domain, name: str = "system", init_box=None, u=None,
                 input_domain=None, test_input=None, weights=None, stage2_options=None,
                 stage1_options=None, state_names=None, output_names=None, input_names=None,
                 periodic=None, guess=None, protocol=None):
        if not isinstance(x, ca.SX):
            raise SystemDefinitionError(
                f"x must be a casadi.SX column of symbols (SX.sym('x', n)), got "
                f"{type(x).__name__}")
        if not x.is_column() or x.numel() < 1 or not x.is_dense():
            raise SystemDefinitionError(f"x must be a dense column vector, got shape {x.shape}")
        if not x.is_valid_input():
            raise SystemDefinitionError("x must consist of pure symbols (SX.sym), not "
                                        "expressions")
        names = [str(s) for s in ca.symvar(x)]
        if len(names) != x.numel() or len(set(names)) != len(names):
            raise SystemDefinitionError(f"the symbols of x must be distinct, got {names}")
        u = self._input_symbols(u, names, input_domain)
        f = _as_sx(f, "f")
        h = _as_sx(h, "h")
        nx = x.numel()
        if f.numel() != nx or not (f.is_column() or f.is_row()):
            raise SystemDefinitionError(f"f must have {nx} entries (one per state), got shape "
                                        f"{f.shape}")
        if h.numel() < 1 or not (h.is_column() or h.is_row()):
            raise SystemDefinitionError(f"h must be a vector with at least one entry, got "
                                        f"shape {h.shape}")
        f = ca.densify(ca.reshape(f, nx, 1))
        h = ca.densify(ca.reshape(h, h.numel(), 1))
        _check_free(f, x, "f", u)
        _check_free(h, x, "h", u)
        self.x, self.u, self.f_expr, self.h_expr = x, u, f, h
        self.nx, self.ny = nx, h.numel()
        self.nu = 0 if u is None else u.numel()
        if not isinstance(name, str) or not name:
            raise SystemDefinitionError("name must be a non-empty string")
        self.name = name
        self.domain = self._box(domain, "domain")
        if init_box is None:
            c = 0.5 * (self.domain[0] + self.domain[1])
            r = 0.5 * (self.domain[1] - self.domain[0])
            init_box = (c - 0.8 * r, c + 0.8 * r)
        self.init_box = self._box(init_box, "init_box")
        self.input_domain = (None if u is None else
                             self._box(input_domain, "input_domain", self.nu))
        if test_input is not None and (u is None or not callable(getattr(test_input, "sample",
                                                                             None))):
            raise SystemDefinitionError(
                "test_input must be a signal with sample(...), e.g. "
                "kkl_casadi.evaluation.inputs.Multisine(...)" if u is not None else
                "test_input is given but u is not: declare the input symbols with u=")
        self.test_input = test_input
        self.weights = self._weights(weights)
        self.stage2_options = self._stage_options(stage2_options, 2)
        self.stage1_options = self._stage_options(stage1_options, 1)
        for what in ("stage2_options", "stage1_options"):
            if self.nu and getattr(self, what).get("traj_fraction", 0):
                raise SystemDefinitionError(f"{what}: traj_fraction > 0 needs an autonomous "
                                            "system (trajectories with inputs depend on the "
                                            "signal); leave it out")
        self.state_names = _names(state_names, self.nx, "x", "state_names")
        self.output_names = _names(output_names, self.ny, "y", "output_names")
        self.input_names = _names(input_names, self.nu, "u", "input_names")
        self.periodic = self._periodic(periodic)
        self.guess = self._guess(guess)
        self.protocol = check_plant_protocol(protocol, SystemDefinitionError)
        args, names_in = ([x], ["x"]) if u is None else ([x, u], ["x", "u"])
        self.f = ca.Function("f", args, [f], names_in, ["f"])
        self.h = ca.Function("h", args, [h], names_in, ["h"])
        self.A = ca.Function("A", args, [ca.densify(ca.jacobian(f, x))], names_in, ["A"])
        self.C = ca.Function("C", args, [ca.densify(ca.jacobian(h, x))], names_in, ["C"])
        self.B = self.D = None
        if u is not None:
            self.B = ca.Function("B", args, [ca.densify(ca.jacobian(f, u))], names_in, ["B"])
            self.D = ca.Function("D", args, [ca.densify(ca.jacobian(h, u))], names_in, ["D"])
        self._torch = None

    def _periodic(self, periodic) -> tuple[int, ...]:
        if periodic is None:
            return ()
        if isinstance(periodic, str) or not all(isinstance(v, str) for v in periodic):
            raise SystemDefinitionError(f"periodic must be a sequence of state names, got "
                                        f"{periodic!r}")
        unknown = [v for v in periodic if v not in self.state_names]
        if unknown:
            raise SystemDefinitionError(f"periodic names {unknown}, which are not states; the "
                                        f"states are {list(self.state_names)}")
        return tuple(sorted({self.state_names.index(v) for v in periodic}))

    def _guess(self, guess) -> np.ndarray:
        if guess is None:
            return 0.5 * (self.init_box[0] + self.init_box[1])
        try:
            g = np.asarray(guess, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            g = np.empty(0)
        if g.size != self.nx or not np.all(np.isfinite(g)):
            raise SystemDefinitionError(f"guess must be {self.nx} finite numbers (one per "
                                        f"state), got {guess!r}")
        return g

    @staticmethod
    def _input_symbols(u, state_names, input_domain):
        if u is None:
            if input_domain is not None:
                raise SystemDefinitionError("input_domain is given but u is not: declare the "
                                            "input symbols with u=")
            return None
        if not isinstance(u, ca.SX) or not u.is_column() or u.numel() < 1 or \
                not u.is_dense() or not u.is_valid_input():
            raise SystemDefinitionError("u must be a dense column of casadi.SX symbols "
                                        "(SX.sym('u', m))")
        un = [str(s) for s in ca.symvar(u)]
        if len(un) != u.numel() or len(set(un)) != len(un):
            raise SystemDefinitionError(f"the symbols of u must be distinct, got {un}")
        clash = sorted(set(un) & set(state_names))
        if clash:
            raise SystemDefinitionError(f"u and x share the symbols {clash}; give inputs their "
                                        "own names")
        if input_domain is None:
            raise SystemDefinitionError("a system with inputs needs input_domain=(lower, upper)"
                                        ", the box U where the inputs live")
        return u

    def _weights(self, weights):
        if weights is None:
            weights = {}
        if not isinstance(weights, dict):
            raise SystemDefinitionError("weights must be a dict with the keys 'Q' and/or 'R', "
                                        f"got a {type(weights).__name__}")
        if set(weights) - {"Q", "R"}:
            raise SystemDefinitionError("weights must be a dict with the keys 'Q' and/or 'R', "
                                        f"got the keys {sorted(map(str, weights))}")
        try:
            Q, R = check_weights(weights.get("Q", 1.0), weights.get("R", 1.0), self.nx,
                                 self.ny)
        except ConfigError as exc:
            raise SystemDefinitionError(f"weights: {exc}") from None
        return {"Q": Q, "R": R}

    @staticmethod
    def _stage_options(opts, stage: int):
        """The plant's defaults for stage ``stage`` (1 or 2), each key and value checked as
        that stage's training checks them."""
        if opts is None:
            return {}
        if stage == 1:
            presets, resolve = STAGE1_PRESETS, resolve_stage1_options
        else:
            presets, resolve = STAGE2_PRESETS, resolve_stage2_options
        what = f"stage{stage}_options"
        if not isinstance(opts, dict):
            raise SystemDefinitionError(f"{what} must be a dict of stage-{stage} options, "
                                        f"got a {type(opts).__name__}")
        unknown = sorted(map(str, set(opts) - set(presets["quick"])))
        if unknown:
            raise SystemDefinitionError(f"{what}: unknown stage-{stage} options {unknown}; "
                                        f"known: {sorted(presets['quick'])}")
        try:
            resolve("quick", opts)
        except ConfigError as exc:
            raise SystemDefinitionError(f"{what}: {exc}") from None
        return dict(opts)

    def _box(self, box, what, n=None):
        """``(lower, upper)`` arrays of a box argument (``domain``, ``init_box``,
        ``input_domain``), checked; see :func:`_read_box` for the accepted forms."""
        n = self.nx if n is None else n
        lo, hi = _read_box(box, what, n, self.name)
        dim = "nx" if what != "input_domain" else "nu"
        if lo.size != n or hi.size != n:
            raise SystemDefinitionError(f"{what} bounds must have length {dim}={n}, got "
                                        f"{lo.size} and {hi.size}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise SystemDefinitionError(f"{what} bounds must be finite")
        if not np.all(lo < hi):
            raise SystemDefinitionError(f"{what}: need lower < upper in every component, got "
                                        f"{lo} and {hi}")
        return lo, hi

    # ------------------------------------------------------------------ derived symbols
    @property
    def _args(self) -> list:
        return [self.x] if self.u is None else [self.x, self.u]

    @property
    def _arg_names(self) -> list:
        return ["x"] if self.u is None else ["x", "u"]

    def _fun(self, name: str, out, out_name: str) -> ca.Function:
        return ca.Function(name, self._args, [out], self._arg_names, [out_name])

    def _expr_of(self, expr, what="expr") -> ca.SX:
        if isinstance(expr, ca.Function):
            n_in = len(self._args)
            if expr.n_in() != n_in or expr.size1_in(0) != self.nx:
                want = f"x alone ({self.nx}x1)" if n_in == 1 else "(x, u)"
                raise SystemDefinitionError(f"{what}: a Function of {want} is expected")
            if not expr.is_a("SXFunction"):
                expr = expr.expand()
            expr = expr(*self._args)
        expr = _as_sx(expr, what)
        _check_free(expr, self.x, what, self.u)
        return expr

    def lie_derivative_expr(self, expr, order: int = 1) -> ca.SX:
        """Symbolic ``L_f^order expr`` (repeated ``jtimes`` along f); any shape."""
        if not isinstance(order, (int, np.integer)) or order < 0:
            raise SystemDefinitionError(f"order must be a non-negative integer, got {order!r}")
        e = self._expr_of(expr)
        shape = e.shape
        v = ca.vec(e)
        for _ in range(int(order)):
            v = ca.jtimes(v, self.x, self.f_expr)
        return ca.reshape(v, shape[0], shape[1])

    def lie_derivative(self, expr=None, order: int = 1) -> ca.Function:
        """``L_f^order expr`` as a ``casadi.Function`` of x (default expr: h).

        ``L_f^0 e = e``, ``L_f^{k+1} e = ∂(L_f^k e)/∂x · f``.  With inputs, the derivative is
        along ``f(x, u)`` with ``u`` frozen, and the Function takes ``(x, u)``.
        """
        e = self.h_expr if expr is None else expr
        out = ca.densify(self.lie_derivative_expr(e, order))
        return self._fun(f"L{order}f", out, "Lf")

    def lie_derivative_matrix(self, M) -> ca.Function:
        """``L_f M(x) = Σ_i ∂M/∂x_i f_i(x)`` for a matrix field M (the L_f P term of eq:PDRE).

        ``M`` is an SX matrix expression in x or a ``casadi.Function`` of x.
        """
        out = ca.densify(self.lie_derivative_expr(M, 1))
        return self._fun("LfM", out, "LfM")

    def observability_map(self, order: int | None = None) -> ca.Function:
        """``O(x) = [h; L_f h; ...; L_f^order h]`` (default order nx − 1)."""
        order = self.nx - 1 if order is None else order
        rows = [self.lie_derivative_expr(self.h_expr, k) for k in range(order + 1)]
        return self._fun("obs", ca.densify(ca.vertcat(*rows)), "O")

    def observability_jacobian(self, order: int | None = None) -> ca.Function:
        """``∂O/∂x`` of :meth:`observability_map`."""
        O = self.observability_map(order)(*self._args)
        return self._fun("dobs", ca.densify(ca.jacobian(O, self.x)), "dO")

    def check_observability(self, *, n_points: int = 256, seed: int = 0,
                            order: int | None = None) -> ObservabilityCheck:
        """Rank test of the observability map at sampled states; refuse a system without one.

        At ``n_points`` states drawn uniformly from the domain (seeded), the numerical rank of
        ``∂O/∂x``, ``O = [h; L_f h; ...; L_f^order h]`` (default ``order = nx − 1``).  Full rank
        at a point means that x is locally determined by y and its first ``order`` derivatives
        there (the observability rank condition).  A KKL observer needs the state to be
        distinguishable from the output — its left inverse τ̂ must exist — so a system of rank
        < nx at *every* point is refused, after a second test with ``order = 2 nx − 1`` (higher
        derivatives can restore the rank of a nonlinear system).

        Raises
        ------
        SystemDefinitionError
            ``h`` does not depend on ``x`` (y carries no information), or the rank is below nx
            at every sampled point.

        Returns
        -------
        ObservabilityCheck
            With ``warnings`` when the rank is full on part of the domain only or the scaled
            ``σ_min/σ_max`` falls below :data:`OBS_WEAK_RATIO` (weakly observable: a detectable
            but badly conditioned case, reported, not refused).
        """
        if not ca.depends_on(self.h_expr, self.x):
            raise SystemDefinitionError(
                f"{self.name}: the output h does not depend on the state, so y carries no "
                "information about x; measure a quantity that depends on x")
        if not isinstance(n_points, (int, np.integer)) or n_points < 1:
            raise SystemDefinitionError(f"n_points must be a positive integer, got "
                                        f"{n_points!r}")
        lo, hi = self.domain
        rng = np.random.default_rng(seed)
        pts = lo + (hi - lo) * rng.random((int(n_points), self.nx))
        if self.u is not None:      # inputs frozen at points of U drawn alongside
            ulo, uhi = self.input_domain
            pts = np.hstack([pts, ulo + (uhi - ulo) * rng.random((int(n_points), self.nu))])
        w = 0.5 * (hi - lo)
        order = self.nx - 1 if order is None else int(order)
        ranks, ratios = self._obs_ranks(pts, w, order)
        if int(ranks.max()) < self.nx:
            order2 = 2 * self.nx - 1
            ranks2, _ = self._obs_ranks(pts, w, order2) if order2 > order else (ranks, None)
            if int(ranks2.max()) < self.nx:
                raise SystemDefinitionError(
                    f"{self.name} is not observable anywhere on its domain: rank ∂O/∂x ≤ "
                    f"{int(ranks2.max())} < nx = {self.nx} at all {n_points} sampled states "
                    f"(O = h and its Lie derivatives up to order {order2}); the KKL map needs "
                    "the state to be distinguishable from y — measure more outputs")
        share = float(np.mean(ranks == self.nx))
        warnings = []
        if share < 1.0:
            warnings.append(f"observability rank < nx on {100 * (1 - share):.1f} % of "
                            f"{n_points} sampled states (order {order}): weakly observable "
                            "there; expect slow convergence or a poor P̂⁻¹ in that region")
        rmin = float(np.min(ratios))
        if share == 1.0 and rmin < OBS_WEAK_RATIO:
            warnings.append(f"observability badly conditioned: σ_min/σ_max of the scaled "
                            f"∂O/∂x down to {rmin:.2e} (below {OBS_WEAK_RATIO:g}); some "
                            "direction of x is nearly invisible in y")
        return ObservabilityCheck(int(n_points), order, int(ranks.min()), int(ranks.max()),
                                  share, rmin, float(np.median(ratios)), tuple(warnings))

    def _obs_ranks(self, pts: np.ndarray, w: np.ndarray, order: int):
        dO = self.observability_jacobian(order).map(pts.shape[0])
        cols = [pts[:, :self.nx].T] + ([pts[:, self.nx:].T] if self.u is not None else [])
        J = np.array(dO(*cols), dtype=float)             # (n_O, nx · N), blocks per point
        J = J.reshape(J.shape[0], pts.shape[0], self.nx).transpose(1, 0, 2) * w
        sv = np.linalg.svd(J, compute_uv=False)          # (N, min(n_O, nx))
        smax = sv[:, :1]
        rank = np.sum(sv > OBS_RANK_RTOL * np.maximum(smax, 1e-300), axis=1)
        ratio = np.where(sv.shape[1] == self.nx, sv[:, -1], 0.0) / np.maximum(smax[:, 0],
                                                                               1e-300)
        return rank, ratio

    # ------------------------------------------------------------------ numerics
    def _point(self, x0) -> np.ndarray:
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.size != self.nx:
            raise SystemDefinitionError(f"a state of {self.name} has {self.nx} entries, got "
                                        f"{x0.size}")
        if not np.all(np.isfinite(x0)):
            raise SystemDefinitionError(f"state {x0} is not finite")
        return x0

    def linearize(self, x0) -> tuple[np.ndarray, np.ndarray]:
        """``(A(x0), C(x0))`` as numpy arrays (a system with inputs: ``frozen(u0).linearize``)."""
        self._autonomous("linearize")
        x0 = self._point(x0)
        return np.array(self.A(x0), dtype=float), np.array(self.C(x0), dtype=float)

    def _autonomous(self, what: str) -> None:
        if self.u is not None:
            raise SystemDefinitionError(f"{what} needs a constant input: call it on "
                                        f"{self.name}.frozen(u0)")

    def equilibria(self, *, n_starts: int = 64, seed: int = 0, tol: float = 1e-10,
                   ) -> list[np.ndarray]:
        """Equilibria ``f(x) = 0`` inside the domain, found by Newton from seeded starts.

        Returns distinct points (sorted by norm), each refined to ``|f| ≤ tol``.
        """
        from scipy.optimize import root

        self._autonomous("equilibria")
        lo, hi = self.domain
        rng = np.random.default_rng(seed)
        starts = [0.5 * (lo + hi), np.clip(np.zeros(self.nx), lo, hi)]
        starts += list(lo + (hi - lo) * rng.random((n_starts, self.nx)))
        found: list[np.ndarray] = []
        scale = float(np.max(hi - lo))
        for s in starts:
            sol = root(lambda v: np.array(self.f(v), dtype=float).ravel(), s,
                       jac=lambda v: np.array(self.A(v), dtype=float), method="hybr",
                       options={"xtol": 1e-13})
            xe = sol.x
            if not np.all(np.isfinite(xe)) or np.any(xe < lo) or np.any(xe > hi):
                continue
            if np.linalg.norm(np.array(self.f(xe), dtype=float)) > tol:
                continue
            if all(np.linalg.norm(xe - e) > 1e-6 * scale for e in found):
                found.append(xe)
        found.sort(key=lambda e: float(np.linalg.norm(e)))
        # exact zeros print nicely and compare exactly
        return [np.where(np.abs(e) < 1e-12 * scale, 0.0, e) for e in found]

    def is_detectable_at(self, x0) -> bool:
        """PBH test of the linearization at x0 (:func:`is_detectable`)."""
        return is_detectable(*self.linearize(x0))[0]

    @property
    def fingerprint(self) -> str:
        """A hash of the model (state names, f, h, domain): identifies checkpoints."""
        parts = [self.name, str(self.x), str(self.f_expr), str(self.h_expr),
                 repr(self.domain[0].tolist()), repr(self.domain[1].tolist())]
        if self.u is not None:
            parts += [str(self.u), repr(self.input_domain[0].tolist()),
                      repr(self.input_domain[1].tolist())]
        text = "|".join(parts)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def to_torch(self) -> TorchSystem:
        """Exported torch modules ``f, h, A, C`` (built once, then cached)."""
        if self._torch is None:
            self._torch = TorchSystem(to_torch(self.f), to_torch(self.h), to_torch(self.A),
                                      to_torch(self.C), self.nx, self.ny, self.name, self.nu,
                                      None if self.B is None else _Matrix(to_torch(self.B),
                                                                          self.nu))
        return self._torch

    def frozen(self, u0) -> "SymbolicSystem":
        """The autonomous system ``ẋ = f(x, u0), y = h(x, u0)`` for a constant input ``u0``
        (equilibria, linearizations and the linear oracle of a system with inputs)."""
        if self.u is None:
            raise SystemDefinitionError(f"{self.name} has no inputs to freeze")
        u0 = np.asarray(u0, dtype=float).reshape(-1)
        if u0.size != self.nu or not np.all(np.isfinite(u0)):
            raise SystemDefinitionError(f"u0 must be a finite vector of length nu={self.nu}, "
                                        f"got {u0.tolist()}")
        f = ca.substitute(self.f_expr, self.u, ca.DM(u0))
        h = ca.substitute(self.h_expr, self.u, ca.DM(u0))
        return SymbolicSystem(self.x, f, h, domain=self.domain, init_box=self.init_box,
                              name=f"{self.name}@u={np.array2string(u0, precision=4)}",
                              weights=self.weights, stage2_options=self.stage2_options,
                              stage1_options=self.stage1_options,
                              state_names=self.state_names, output_names=self.output_names,
                              periodic=[self.state_names[i] for i in self.periodic],
                              guess=self.guess, protocol=self.protocol)

    def __repr__(self) -> str:
        inputs = "" if self.u is None else (
            f", nu={self.nu}, input_domain=({self.input_domain[0].tolist()}, "
            f"{self.input_domain[1].tolist()})")
        return (f"SymbolicSystem(name={self.name!r}, nx={self.nx}, ny={self.ny}, "
                f"domain=({self.domain[0].tolist()}, {self.domain[1].tolist()}){inputs})")

