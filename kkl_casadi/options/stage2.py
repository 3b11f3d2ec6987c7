"""Stage-2 options: the presets of :func:`kkl_casadi.kkl.train_observer` and their check.

:data:`PRESETS` — ``smoke`` is a plumbing check (seconds, untrained), ``quick`` a few CPU
minutes per variant, ``paper`` the paper's N = 5·10⁴ samples.  Options:

================  =============================================================================
option            meaning
================  =============================================================================
nz                latent dimension (None: :func:`default_nz`, max(2·nx, ny·(nx + 1)))
rate, eps         certified NodeREN contraction rate and its margin
affine_injection  y enters φ̂ affinely (D₁₂ = 0) instead of through the tanh layer
poles,            heuristic variant: "bessel", "butterworth" or explicit poles, and their scale
pole_scale
radius            r of the ball B_r(T̂(x)) of perturbed latent states for ℓ_opt
w_pde, w_inv,     weights of ℓ_pde, ℓ_inv, ℓ_opt and of the measurement-gain term of the latent
w_opt, w_gain     ℓ_opt
w_pde_state       weight of ℓ_pde in the state's units, |∂τ̂/∂z (∂T̂/∂x f − φ̂)|² (beyond the paper;
                  0: off)
lr, lr_min_ratio  Adam learning rate, cosine decay to ``lr · lr_min_ratio``
warmup            linear warm-up over this fraction of the iterations
init_scale        scale of the random NodeREN initialisation
skip              linear skip path in T̂ and τ̂
grad_clip         gradient-norm clip (0: off)
n_train, n_val    uniform samples of the domain: training / validation
iters, batch      Adam iterations and mini-batch size
hidden, layers    width and depth of the T̂, τ̂ MLPs
nq                NodeREN neurons
val_every,        validation and checkpoint periods (iterations)
ckpt_every
dtype             training dtype
lm_steps,         Levenberg–Marquardt steps after Adam (:mod:`kkl_casadi.kkl.polish`) and the points
lm_points         of each step (0 steps: no polish)
lm_mu, lm_chunk   initial LM damping; checkpoint every ``lm_chunk`` LM steps
traj_fraction,    share of the training and validation points drawn along noise-free plant
traj_horizon      trajectories from the init box over ``traj_horizon`` seconds instead of
                  uniformly in the domain (for a plant that lives on an attractor)
traj_speed        share of those trajectory points drawn uniformly in arc length (the state
                  scaled by the domain) instead of in time: more samples where the state moves
                  fast (:func:`kkl_casadi.sampling.trajectory_points`)
restarts,         trainings from as many seeds (:func:`kkl_casadi.kkl.restart_seed`; the first is
restart_select,   the run's own); kept is the one of lowest Test-M RMSE on ``restart_traj``
restart_traj      validation trajectories (``"trajectories"``,
                  :func:`kkl_casadi.kkl.trajectory_score`) or of lowest training objective on
                  the validation points (``"loss"``, :func:`kkl_casadi.kkl.selection_loss`);
                  the others stay on disk
shoot_iters,      trajectory consistency (:mod:`kkl_casadi.kkl.shooting`): this many Adam
shoot_lr          iterations after the polish, at ``shoot_lr`` with cosine decay, on eq:loss_L
                  plus ℓ_traj (0: off)
shoot_window,     ℓ_traj's windows: length H (s), windows per iteration, and the noise-free
shoot_batch,      trajectories (over ``traj_horizon`` seconds from the init box, at the plant's
shoot_traj        protocol dt) they are cut from
w_traj,           weights of ``|τ̂(z) − x|²`` and ``|z − T̂(x)|²`` along the windows
w_traj_latent
================  =============================================================================

Why the values are what they are, with the measurements: docs/notes/2026-12-16-stage2-polish.md
and docs/notes/2026-12-16-stage2-gain-term-and-iterations.md.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError
from ._checks import check_integers, preset_with

__all__ = ["ADDED_OPTIONS", "ARCH_KEYS", "PRESETS", "RESTART_KEYS", "RESTART_SELECT", "SHOOT_KEYS",
           "default_nz",
           "poles_arg", "resolve_stage2_options"]

_COMMON = {
    "nz": None,              # None -> default_nz(nx, ny) = max(2 nx, ny (nx + 1))
    "rate": 0.1,             # certified NodeREN contraction rate
    "eps": 1e-3,
    # better on Test M: docs/notes/2026-12-16-stage2-gain-term-and-iterations.md
    "affine_injection": True,
    "poles": "bessel",       # heuristic variant: "bessel", "butterworth" or a list of poles
    "pole_scale": 1.0,
    "radius": 0.1,           # r of the ball B_r(T̂(x)) for ℓ_opt (and of δy, gain term)
    "w_gain": 10.0,          # weight of the measurement-gain term of the latent ℓ_opt
    "w_pde": 1.0, "w_inv": 1.0, "w_opt": 1.0,
    "w_pde_state": 0.0,      # weight of ℓ_pde in the state's units (losses.kkl_losses; 0: off)
    "lr_min_ratio": 0.05,    # cosine decay to lr * lr_min_ratio
    "warmup": 0.05,          # linear lr warm-up over this fraction of the iterations
    "init_scale": 0.5,
    "skip": True,            # linear skip path in T̂ and τ̂ (ScaledMLP)
    "grad_clip": 10.0,
    "lm_steps": 0,           # Levenberg–Marquardt steps after Adam (0: off)
    "lm_points": 200,        # training points per LM step (their rows: nz + 2 nx + nx ny)
    "lm_mu": 1e-3,           # initial LM damping (relative to mean diag JᵀJ)
    "lm_chunk": 10,          # checkpoint every this many LM steps
    "traj_fraction": 0.0,    # share of the samples taken along plant trajectories
    "traj_horizon": 30.0,    # their length (s), from the init box
    "traj_speed": 0.0,       # share of those drawn uniformly in arc length, not in time
    "restarts": 1,           # trainings from different seeds, the best on validation kept
    "restart_select": "trajectories",  # ... by Test-M RMSE on validation trajectories, or "loss"
    "restart_traj": 50,      # how many validation trajectories
    "shoot_iters": 0,        # Adam iterations of the trajectory-consistency phase (0: off)
    "shoot_window": 1.0,     # its window length H (s)
    "shoot_batch": 32,       # windows per iteration
    "shoot_traj": 64,        # noise-free plant trajectories the windows are cut from
    "shoot_lr": 1e-3,        # the phase's Adam learning rate (cosine decay, lr_min_ratio)
    "w_traj": 1.0,           # weight of |τ̂(z) − x|² along the windows
    "w_traj_latent": 1.0,    # weight of |z − T̂(x)|² along the windows
}

PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=256, n_val=128, iters=30, batch=64, lr=3e-3, hidden=16,
                  layers=2, nq=8, val_every=15, ckpt_every=15, dtype="float64", lm_steps=2,
                  lm_points=16, lm_chunk=1),
    "quick": dict(_COMMON, n_train=5000, n_val=1000, iters=2000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32",
                  lm_steps=600, lm_points=50, lm_chunk=50),
    # the paper's N = 5·10⁴ samples; the quick networks trained twice as long (the choice,
    # on validation trajectories, against 64 × 2 maps and longer runs: docs/notes/)
    "paper": dict(_COMMON, n_train=50000, n_val=5000, iters=4000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32",
                  lm_steps=1200, lm_points=50, lm_chunk=50),
}

#: architecture options recorded in a checkpoint (the model is rebuilt from them)
ARCH_KEYS = ("nz", "nq", "hidden", "layers", "rate", "eps", "affine_injection", "poles",
              "pole_scale", "dtype", "init_scale", "skip")

#: options introduced after checkpoints were first written, with the value that reproduces
#: the behaviour before them (a checkpoint without the key resumes under that value)
ADDED_OPTIONS = {"traj_fraction": 0.0, "traj_horizon": 30.0, "traj_speed": 0.0,
                  "restarts": 1, "restart_select": "trajectories", "restart_traj": 50,
                  "w_pde_state": 0.0, "shoot_iters": 0, "shoot_window": 1.0,
                  "shoot_batch": 32, "shoot_traj": 64, "shoot_lr": 1e-3, "w_traj": 1.0,
                  "w_traj_latent": 1.0}
#: the options of the trajectory-consistency phase (after Adam and the polish): a checkpoint
#: that has not reached the phase continues into it under new values
SHOOT_KEYS = ("shoot_iters", "shoot_window", "shoot_batch", "shoot_traj", "shoot_lr", "w_traj",
              "w_traj_latent")
#: how stage 2 scores a restart
RESTART_SELECT = ("trajectories", "loss")
#: the options of the choice among restarts, left out of each restart's own training
RESTART_KEYS = ("restarts", "restart_select", "restart_traj")


def resolve_stage2_options(preset: str = "quick", options: Mapping[str, Any] | None = None
                           ) -> dict:
    """The stage-2 training options: the preset ``preset`` updated by ``options``, each checked.

    Raises
    ------
    ConfigError
        An unknown preset or option, or a value out of its range.
    """
    cfg = preset_with(PRESETS, preset, options, "stage-2 option")
    check_integers(cfg, ("n_train", "n_val", "iters", "batch", "hidden", "layers", "nq",
                         "lm_points", "lm_chunk", "lm_steps", "restarts", "restart_traj",
                         "shoot_iters", "shoot_batch", "shoot_traj"),
                   {"lm_steps": 0, "shoot_iters": 0})
    for k in ("lr", "radius", "rate", "eps", "lm_mu", "shoot_window", "shoot_lr"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] > 0):
            raise ConfigError(f"{k} must be a positive number, got {cfg[k]!r}")
    for k in ("w_pde", "w_inv", "w_opt", "w_gain", "w_pde_state", "warmup", "traj_fraction",
              "traj_speed", "w_traj", "w_traj_latent"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] >= 0):
            raise ConfigError(f"{k} must be a non-negative number, got {cfg[k]!r}")
    for k in ("traj_fraction", "traj_speed"):
        if cfg[k] > 1:
            raise ConfigError(f"{k} is a fraction of the samples in [0, 1], got {cfg[k]!r}")
    if not (isinstance(cfg["traj_horizon"], (int, float)) and math.isfinite(cfg["traj_horizon"])
            and cfg["traj_horizon"] > 0):
        raise ConfigError(f"traj_horizon must be a positive number of seconds, got "
                          f"{cfg['traj_horizon']!r}")
    if cfg["shoot_iters"] > 0:
        if cfg["shoot_window"] >= cfg["traj_horizon"]:
            raise ConfigError(f"shoot_window ({cfg['shoot_window']} s) must be shorter than "
                              f"traj_horizon ({cfg['traj_horizon']} s), the length of the "
                              "trajectories the windows are cut from; shorten it")
        if cfg["w_traj"] == 0 and cfg["w_traj_latent"] == 0:
            raise ConfigError("shoot_iters > 0 with w_traj = w_traj_latent = 0 trains on no "
                              "trajectory term; give one of them a positive weight or set "
                              "shoot_iters to 0")
    if cfg["restart_select"] not in RESTART_SELECT:
        raise ConfigError(f"restart_select must be one of {sorted(RESTART_SELECT)}, got "
                          f"{cfg['restart_select']!r}")
    if not isinstance(cfg["poles"], str):
        p = np.asarray(cfg["poles"], dtype=complex).ravel()
        cfg["poles"] = [[float(a.real), float(a.imag)] for a in p]
    return cfg


def poles_arg(poles):
    """The ``poles`` option as the heuristic variant takes it: a name, or complex poles from
    their ``[re, im]`` pairs."""
    if isinstance(poles, str):
        return poles
    return [complex(a, b) for a, b in poles]


def default_nz(nx: int, ny: int) -> int:
    """Default latent dimension ``max(2 nx, ny (nx + 1))``.

    ``2 nx`` is the paper's choice for its one-output benchmarks.  For several outputs the
    construction of Andrieu & Praly (2006) filters every output channel through ``nx + 1``
    stable filters, i.e. ``ny (nx + 1)`` latent states; the default takes the larger of the two
    (the quadruple tank: nx = 4, ny = 2 → 10), so that an injective T̂ is not ruled out by a
    small latent space.  ℓ_inv of the trained model measures whether it was injective enough.
    """
    return max(2 * int(nx), int(ny) * (int(nx) + 1))
