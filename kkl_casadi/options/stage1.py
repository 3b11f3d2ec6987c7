"""Stage-1 options: the presets of :func:`kkl_casadi.riccati.train_info_inv` and their check.

``smoke`` is a plumbing check (seconds, untrained); ``quick`` fits in a few CPU minutes per R;
``paper`` follows the paper's N = 5·10⁴ samples with a Levenberg–Marquardt polish.  Why the
values are what they are, with the measurements: docs/notes/2026-12-16-stage1-lm-polish.md
and docs/notes/2026-12-17-stage1-validation-loss.md.

=================  ===========================================================================
option             meaning
=================  ===========================================================================
n_train, n_val     uniform samples of the domain (eq:dataset): training / validation (the
                   validation loss picks the weights; metrics use a third, held-out sample)
epochs, batch      Adam epochs and mini-batch size
lr, lr_min         cosine learning rate from ``lr`` to ``lr_min`` over all iterations
patience           early stopping: epochs without a better validation loss
eq_weight          weight of ``‖P̂⁻¹(x_e) − S_e‖²/‖S_e‖²`` at detectable equilibria
anchor             hard constraint ``P̂⁻¹(x_e) = S`` at the first detectable equilibrium
ref_are            parametrise the network around that S (else around ``s·I``)
grow               fraction of the iterations over which the sampled box grows from 10 % to
                   100 % about the equilibrium (0: off)
hidden             MLP widths
dtype              Adam dtype (the polish always runs in float64)
grid               points per axis for ``λ_min(P̂⁻¹)``
ckpt_every         checkpoint every this many epochs
res_norm           exponent p of the detached per-sample weight
                   ``(1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ + ‖L_f P̂⁻¹‖)/‖Q‖)^(−2p)`` on ‖ϱ‖²
sup_weight, sup_n  weight and count of the supervised term ``‖P̂⁻¹ − Π‖²/‖Π‖²`` on Riccati
                   targets Π (:func:`~.targets.riccati_targets`)
sup_T, sup_dt,     horizon, step and forgetting tolerance of those targets
sup_tol
polish_method      ``"lbfgs"`` (full batch) or ``"lm"`` (Levenberg–Marquardt on random subsets,
                   :mod:`kkl_casadi.least_squares`, J Jᵀ from :mod:`.gram`)
polish_iters       L-BFGS evaluations or LM steps after Adam (0: no polish)
polish_n           the polish runs on the first ``polish_n`` training samples
polish_sup         weight of the supervised term in the polish
polish_chunk       validate and checkpoint every this many polish iterations
polish_history     L-BFGS curvature pairs
lm_mu              initial LM damping
lm_rows,           residual rows and Riccati-target rows of one LM step
lm_sup_rows
lm_max_rows        cap on the Gram rows of one LM step, (lm_rows + lm_sup_rows)·nx(nx + 1)/2;
                   above it both counts shrink in proportion (0: no cap). Paper: 10 500, which
                   leaves plants with nx ≤ 3 at 1500 + 250 and gives nx = 4 900 + 150
lm_gram            dtype of the Gram matrix J Jᵀ
lm_solver          ``"cholesky"`` (form J Jᵀ, factor it) or ``"cg"`` (matrix-free: conjugate
                   gradients on JᵀJ + λI through the products J d and Jᵀ y, cost linear in
                   the rows, in float64; ``lm_max_rows`` and ``lm_gram`` do not apply)
lm_cg_iters,       CG iterations per damping value and the relative residual that stops them
lm_cg_rtol
traj_fraction,     share of the training and validation samples, and of the starts of the
traj_horizon       Riccati targets, drawn along noise-free plant trajectories from the init box
                   over ``traj_horizon`` seconds instead of uniformly in the domain (for a
                   plant that lives on an attractor; :mod:`kkl_casadi.sampling`)
traj_speed         share of those trajectory points drawn uniformly in arc length instead of
                   in time (more of them where the state moves fast)
val_metric         the validation loss that picks the weights (early stopping, polish):
                   ``"plain"`` mean ‖ϱ‖²/‖Q‖² (the reported ``pdre_residual_rel``) or
                   ``"relative"``, each sample weighted as in the Adam loss (``res_norm``), so
                   that a few samples with huge terms do not decide alone
=================  ===========================================================================
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from ..errors import ConfigError
from .dtypes import DTYPES

__all__ = ["PRESETS", "lm_sizes", "resolve_stage1_options"]

_COMMON = dict(lr=3e-3, lr_min=1e-5, eq_weight=10.0, anchor=True, ref_are=True, grow=0.0,
               dtype="float64", res_norm=1.0, sup_weight=1.0, sup_n=20_000, sup_T=20.0,
               sup_dt=0.02, sup_tol=1e-2, polish_iters=0, polish_n=10_000, polish_sup=10.0,
               polish_chunk=100, polish_history=50, polish_method="lbfgs", lm_mu=1e-3,
               lm_rows=1000, lm_sup_rows=500, lm_max_rows=0, lm_gram="float64",
               lm_solver="cholesky", lm_cg_iters=200, lm_cg_rtol=1e-6,
               traj_fraction=0.0, traj_horizon=30.0, traj_speed=0.0, val_metric="plain")
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=1024, n_val=256, epochs=4, batch=256, lr_min=1e-4,
                  patience=50, hidden=(32, 32), grid=41, ckpt_every=1, sup_n=128, sup_T=8.0,
                  sup_dt=0.1, polish_iters=30, polish_n=512, polish_chunk=10),
    "quick": dict(_COMMON, n_train=50_000, n_val=10_000, epochs=150, batch=1000, patience=40,
                  hidden=(64, 64, 64), grid=201, ckpt_every=5, dtype="float32",
                  polish_iters=1000, polish_n=5000),
    "paper": dict(_COMMON, n_train=50_000, n_val=10_000, epochs=350, batch=1000, patience=80,
                  hidden=(64, 64, 64), grid=201, ckpt_every=5, dtype="float32",
                  polish_method="lm", polish_iters=80, polish_chunk=10, polish_n=20_000,
                  polish_sup=1.0, lm_rows=1500, lm_sup_rows=250, lm_max_rows=10_500,
                  lm_gram="float32"),
}


def resolve_stage1_options(preset: str | Mapping = "quick", options: Mapping | None = None,
                           dtype=None) -> dict:
    """The stage-1 training options, each checked.

    Parameters
    ----------
    preset : str or dict
        A name of :data:`PRESETS`, or a dict of options updating ``"quick"``.
    options : dict, optional
        Options overriding the preset (keys of :data:`PRESETS` ``["quick"]``).
    dtype : str or torch.dtype, optional
        The Adam dtype, overriding the options' ``dtype``.

    Returns
    -------
    dict
        Every option, with ``name`` the preset's name (``"custom"`` for a dict).

    Raises
    ------
    ConfigError
        An unknown preset or option, or a value out of its range.
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        cfg = dict(PRESETS[preset], name=preset)
    elif isinstance(preset, Mapping):
        cfg = dict(PRESETS["quick"], name="custom")
        cfg.update(preset)
    else:
        raise ConfigError(f"preset must be a name or a dict, got {preset!r}")
    for k, v in (options or {}).items():
        if k not in PRESETS["quick"]:
            raise ConfigError(f"unknown training option {k!r}; known: {sorted(PRESETS['quick'])}")
        cfg[k] = v
    for k in ("n_train", "n_val", "epochs", "batch", "grid", "ckpt_every"):
        if int(cfg[k]) < 1:
            raise ConfigError(f"{k} must be >= 1, got {cfg[k]}")
        cfg[k] = int(cfg[k])
    if cfg["dtype"] not in DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(DTYPES)}, got {cfg['dtype']!r}")
    if not (cfg["lr"] > 0 and cfg["lr_min"] >= 0 and cfg["eq_weight"] >= 0):
        raise ConfigError("lr must be > 0, lr_min and eq_weight >= 0")
    if not (cfg["res_norm"] >= 0 and cfg["sup_weight"] >= 0 and 0 <= cfg["grow"] <= 1):
        raise ConfigError("res_norm and sup_weight must be >= 0 and grow in [0, 1]")
    cfg["sup_n"] = int(cfg["sup_n"])
    if cfg["sup_weight"] > 0 and (cfg["sup_n"] < 1 or not (cfg["sup_T"] > 0 and cfg["sup_dt"] > 0
                                                           and cfg["sup_tol"] > 0)):
        raise ConfigError("with sup_weight > 0, sup_n must be >= 1 and sup_T, sup_dt, sup_tol > 0")
    for k in ("polish_iters", "polish_n", "polish_chunk", "polish_history"):
        if int(cfg[k]) != cfg[k] or int(cfg[k]) < (0 if k == "polish_iters" else 1):
            raise ConfigError(f"{k} must be an integer >= {0 if k == 'polish_iters' else 1}, "
                              f"got {cfg[k]!r}")
        cfg[k] = int(cfg[k])
    if cfg["polish_n"] > cfg["n_train"]:
        raise ConfigError(f"polish_n={cfg['polish_n']} exceeds n_train={cfg['n_train']}: the "
                          "polish runs on a subset of the training samples")
    if not cfg["polish_sup"] >= 0:
        raise ConfigError(f"polish_sup must be >= 0, got {cfg['polish_sup']!r}")
    if cfg["polish_method"] not in ("lbfgs", "lm"):
        raise ConfigError(f"polish_method must be 'lbfgs' or 'lm', got {cfg['polish_method']!r}")
    for k in ("lm_rows", "lm_sup_rows", "lm_max_rows"):
        lo = 0 if k == "lm_max_rows" else 1
        if isinstance(cfg[k], bool) or int(cfg[k]) != cfg[k] or int(cfg[k]) < lo:
            raise ConfigError(f"{k} must be an integer >= {lo}, got {cfg[k]!r}"
                              + (" (0: no cap)" if lo == 0 else ""))
        cfg[k] = int(cfg[k])
    if cfg["val_metric"] not in ("plain", "relative"):
        raise ConfigError(f"val_metric must be 'plain' or 'relative', got "
                          f"{cfg['val_metric']!r}")
    if cfg["lm_solver"] not in ("cholesky", "cg"):
        raise ConfigError(f"lm_solver must be 'cholesky' or 'cg', got {cfg['lm_solver']!r}")
    it = cfg["lm_cg_iters"]
    if isinstance(it, bool) or not isinstance(it, (int, float)) or not math.isfinite(it) \
            or int(it) != it or int(it) < 1:
        raise ConfigError(f"lm_cg_iters must be an integer >= 1, got {it!r}")
    cfg["lm_cg_iters"] = int(it)
    if isinstance(cfg["lm_cg_rtol"], bool) or not isinstance(cfg["lm_cg_rtol"], (int, float)) \
            or not 0 < cfg["lm_cg_rtol"] < 1:
        raise ConfigError(f"lm_cg_rtol must be a number in (0, 1), got {cfg['lm_cg_rtol']!r}")
    cfg["lm_cg_rtol"] = float(cfg["lm_cg_rtol"])
    if cfg["lm_gram"] not in DTYPES:
        raise ConfigError(f"lm_gram must be one of {sorted(DTYPES)}, got {cfg['lm_gram']!r}")
    if not (cfg["lm_mu"] > 0 and math.isfinite(cfg["lm_mu"])):
        raise ConfigError(f"lm_mu must be a positive finite float, got {cfg['lm_mu']!r}")
    cfg["hidden"] = [int(h) for h in cfg["hidden"]]
    frac, hor = cfg["traj_fraction"], cfg["traj_horizon"]
    for k in ("traj_fraction", "traj_speed"):
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            raise ConfigError(f"{k} must be a number in [0, 1], got {v!r}")
    if isinstance(hor, bool) or not isinstance(hor, (int, float)) or not (
            hor > 0 and math.isfinite(hor)):
        raise ConfigError(f"traj_horizon must be a positive finite number of seconds, got "
                          f"{hor!r}")
    cfg["traj_fraction"], cfg["traj_horizon"] = float(frac), float(hor)
    cfg["traj_speed"] = float(cfg["traj_speed"])
    if dtype is not None:
        if isinstance(dtype, str):
            if dtype not in DTYPES:
                raise ConfigError(f"dtype must be float32 or float64, got {dtype!r}")
            cfg["dtype"] = dtype
        elif str(dtype) in ("torch.float32", "torch.float64"):
            cfg["dtype"] = str(dtype).removeprefix("torch.")
        else:
            raise ConfigError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    return cfg


def lm_sizes(cfg, nx: int) -> tuple[int, int]:
    """Residual and Riccati-target samples of one LM step for a plant with ``nx`` states.

    One sample gives nx(nx + 1)/2 rows of the Gram matrix J Jᵀ. When ``lm_max_rows`` > 0 and
    (``lm_rows`` + ``lm_sup_rows``)·nx(nx + 1)/2 exceeds it, both counts shrink in proportion
    (each at least 1): the Gram product grows with the square of the rows and its Cholesky
    factor with the cube, so uncapped a step's cost grows with nx⁴ to nx⁶.
    """
    n_res, n_sup, cap = cfg["lm_rows"], cfg["lm_sup_rows"], cfg["lm_max_rows"]
    if cfg.get("lm_solver", "cholesky") == "cg":  # matrix-free: the cost is linear in the rows
        return n_res, n_sup
    m = nx * (nx + 1) // 2
    if cap and (n_res + n_sup) * m > cap:
        scale = cap / ((n_res + n_sup) * m)
        n_res, n_sup = max(1, int(n_res * scale)), max(1, int(n_sup * scale))
    return n_res, n_sup
