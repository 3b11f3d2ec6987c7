"""Stage-2 variants and presets: the tables of :func:`~.train.train_observer`.

:data:`VARIANTS` — the four learned observers (names as in metrics.json):

==========  ==============  ====================================  ==========================
variant     observer name   latent dynamics φ̂                    loss
==========  ==============  ====================================  ==========================
opt         kkl_opt         NodeREN (contracting by construction)  ℓ_pde + ℓ_inv + ℓ_opt
                                                                   (the paper's form)
opt_latent  kkl_opt_latent  NodeREN                                ℓ_pde + ℓ_inv + ℓ_opt in
                                                                   the full latent form, with
                                                                   the measurement gain
contract    kkl_contract    NodeREN                                ℓ_pde + ℓ_inv
heuristic   kkl_heuristic   fixed ż = Dz + Fy (Bessel poles)       ℓ_pde + ℓ_inv
==========  ==============  ====================================  ==========================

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
lm_steps,         Levenberg–Marquardt steps after Adam (:mod:`.polish`) and the training points
lm_points         of each step (0 steps: no polish)
lm_mu, lm_chunk   initial LM damping; checkpoint every ``lm_chunk`` LM steps
traj_fraction,    share of the training and validation points drawn along noise-free plant
traj_horizon      trajectories from the init box over ``traj_horizon`` seconds instead of
                  uniformly in the domain (for a plant that lives on an attractor)
traj_speed        share of those trajectory points drawn uniformly in arc length (the state
                  scaled by the domain) instead of in time: more samples where the state moves
                  fast (:func:`kkl_casadi.sampling.trajectory_points`)
restarts,         trainings from as many seeds (:func:`~.train.restart_seed`; the first is the
restart_select,   run's own); kept is the one of lowest Test-M RMSE on ``restart_traj``
restart_traj      validation trajectories (``"trajectories"``, :func:`~.train.trajectory_score`)
                  or of lowest training objective on the validation points (``"loss"``,
                  :func:`~.train.selection_loss`); the others stay on disk
================  =============================================================================

Why the values are what they are, with the measurements: docs/results.md (stage 2).
"""

from __future__ import annotations

from typing import Any

import torch

from ..errors import ConfigError

VARIANTS = {
    "opt": {"name": "kkl_opt", "latent": "noderen", "l_opt": "paper"},
    "opt_latent": {"name": "kkl_opt_latent", "latent": "noderen", "l_opt": "latent"},
    "contract": {"name": "kkl_contract", "latent": "noderen", "l_opt": None},
    "heuristic": {"name": "kkl_heuristic", "latent": "linear", "l_opt": None},
}

_COMMON = {
    "nz": None,              # None -> default_nz(nx, ny) = max(2 nx, ny (nx + 1))
    "rate": 0.1,             # certified NodeREN contraction rate
    "eps": 1e-3,
    "affine_injection": True,  # measured better on Test M (docs/results.md)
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
}

PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=256, n_val=128, iters=30, batch=64, lr=3e-3, hidden=16,
                  layers=2, nq=8, val_every=15, ckpt_every=15, dtype="float64", lm_steps=2,
                  lm_points=16, lm_chunk=1),
    "quick": dict(_COMMON, n_train=5000, n_val=1000, iters=2000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32",
                  lm_steps=600, lm_points=50, lm_chunk=50),
    # the paper's N = 5·10⁴ samples; the quick networks trained twice as long (the choice,
    # on validation trajectories, against 64 × 2 maps and longer runs: docs/results.md)
    "paper": dict(_COMMON, n_train=50000, n_val=5000, iters=4000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32",
                  lm_steps=1200, lm_points=50, lm_chunk=50),
}

#: architecture options recorded in a checkpoint (the model is rebuilt from them)
_ARCH_KEYS = ("nz", "nq", "hidden", "layers", "rate", "eps", "affine_injection", "poles",
              "pole_scale", "dtype", "init_scale", "skip")


def _dtype(name: str) -> torch.dtype:
    try:
        return {"float32": torch.float32, "float64": torch.float64}[name]
    except KeyError:
        raise ConfigError(f"dtype must be 'float32' or 'float64', got {name!r}") from None


def _poles_arg(poles):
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
