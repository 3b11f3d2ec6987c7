"""Options of ``kkl_regress`` in a run: the presets of :func:`kkl_casadi.kkl.train_regression_kkl`.

The regression KKL (:mod:`kkl_casadi.kkl.regress`) fixes ``ż = Fz + Gy`` with ``F = −diag(λ)``
and fits its maps by least squares on simulated trajectories.  A run chooses the rates itself:

================  =============================================================================
option            meaning
================  =============================================================================
rate_scales       the candidate banks: ``λ_min = s · ω`` for each ``s``, where ``ω`` is the
                  output's measured rate (:func:`kkl_casadi.kkl.regress.output_rate`), and
                  ``2 nx + 1`` rates spaced geometrically in ``[λ_min, rate_ratio · λ_min]``
rate_ratio        ``λ_max / λ_min`` of every bank
screen_iters      Adam iterations of every candidate before the choice; the chosen one goes on
                  to ``iters`` on the same schedule (the others stop there)
val_traj          validation trajectories (Test M, a seed of their own) that choose the bank
n_traj, span      noise-free training trajectories from the init box, and the length of each
                  kept after the filters' transient, in units of ``1/ω`` (each bank drops its
                  first ``6 / λ_min`` seconds)
iters, batch, lr  Adam iterations (cosine schedule), mini-batch size, learning rate
hidden, layers    width and depth of the tanh MLPs ``T̂`` and ``τ̂``
dtype             dtype of the maps and their fit (the plant and the filters run in float64)
heldout           share of the training trajectories held out to report the fit
================  =============================================================================

Why these values: docs/results.md, "Fixed filters fitted by regression" (the bank chosen on
validation trajectories per plant was ``λ_min`` between 0.19 ω and 0.37 ω on Rössler, Lorenz
and ``vdp_cubic``; the candidates bracket it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError
from ._checks import check_integers, preset_with
from .dtypes import DTYPES

__all__ = ["PRESETS", "resolve_regress_options"]

_COMMON = {"rate_scales": [0.2, 0.4, 0.8], "rate_ratio": 10.0, "lr": 1e-2, "heldout": 0.1,
           "span": 30.0, "dtype": "float32"}

# every bank fitted to the end before the choice (screen_iters = iters): after a fifth of the
# iterations the faster banks lead, and the choice differs from the one after the whole fit;
# quick takes the two banks the validation choices of bench_regress.py fell between
# (docs/results.md, "kkl_regress in a run")
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, rate_scales=[0.4, 0.8], n_traj=12, span=10.0, iters=40,
                  screen_iters=20, batch=256, hidden=16, layers=2, val_traj=4,
                  dtype="float64"),
    "quick": dict(_COMMON, rate_scales=[0.2, 0.4], n_traj=100, iters=12000,
                  screen_iters=12000, batch=1024, hidden=64, layers=3, val_traj=50),
    "paper": dict(_COMMON, n_traj=200, iters=12000, screen_iters=12000, batch=2048,
                  hidden=64, layers=3, val_traj=100),
}


def resolve_regress_options(preset: str = "quick", options: Mapping[str, Any] | None = None
                            ) -> dict:
    """The options of ``kkl_regress``: the preset ``preset`` updated by ``options``, checked.

    Raises
    ------
    ConfigError
        An unknown preset or option, or a value out of its range.
    """
    cfg = preset_with(PRESETS, preset, options, "kkl_regress option")
    ints = ("n_traj", "iters", "screen_iters", "batch", "hidden", "layers", "val_traj")
    check_integers(cfg, ints, {"n_traj": 2})
    cfg.update({k: int(cfg[k]) for k in ints})
    for k in ("lr", "span"):
        if isinstance(cfg[k], bool) or not (isinstance(cfg[k], (int, float))
                                             and math.isfinite(cfg[k]) and cfg[k] > 0):
            raise ConfigError(f"{k} must be a positive number, got {cfg[k]!r}")
    if isinstance(cfg["rate_ratio"], bool) or not (
            isinstance(cfg["rate_ratio"], (int, float)) and math.isfinite(cfg["rate_ratio"])
            and cfg["rate_ratio"] > 1):
        raise ConfigError(f"rate_ratio (λ_max / λ_min) must be a number > 1, got "
                          f"{cfg['rate_ratio']!r}")
    scales = cfg["rate_scales"]
    if isinstance(scales, (int, float)) and not isinstance(scales, bool):
        scales = [scales]
    try:
        s = [float(v) for v in scales]
    except (TypeError, ValueError):
        s = []
    if not s or not all(math.isfinite(v) and v > 0 for v in s) or len(set(s)) != len(s):
        raise ConfigError(f"rate_scales must be distinct positive numbers (λ_min / ω of each "
                          f"candidate bank), got {cfg['rate_scales']!r}")
    cfg["rate_scales"] = s
    if cfg["screen_iters"] > cfg["iters"]:
        raise ConfigError(f"screen_iters ({cfg['screen_iters']}) must not exceed iters "
                          f"({cfg['iters']}): the chosen bank goes on from there to iters")
    if cfg["dtype"] not in DTYPES:
        raise ConfigError(f"dtype must be one of {list(DTYPES)}, got {cfg['dtype']!r}")
    if not (isinstance(cfg["heldout"], (int, float)) and 0 <= cfg["heldout"] < 1):
        raise ConfigError(f"heldout must lie in [0, 1), got {cfg['heldout']!r}")
    return cfg
