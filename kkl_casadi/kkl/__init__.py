"""Stage 2 — the contracting, locally optimal KKL observer (paper §5).

==============  =============================================================================
module          what it computes
==============  =============================================================================
``noderen``     contracting NodeREN ``φ̂(z, y)`` and the fixed linear latent ``ż = Dz + Fy``
``maps``        the maps ``T̂``, ``τ̂`` (scaled MLPs)
``losses``      ``ℓ_pde``, ``ℓ_inv``, ``ℓ_opt`` (eq:loss_L) and the gains Ψ̂_KKL, ψ̂, Ψ̂_opt
``model``       :class:`KKLModel`, :class:`KKLObserver`, :func:`build_model`
``objective``   eq:loss_L bound to a model (:class:`LossContext`), :func:`evaluate_losses`
``run``         one resumable training (Adam, the Levenberg–Marquardt ``polish``, then the
                trajectory-consistency phase)
``shooting``    ℓ_traj, the multiple-shooting loss along simulated plant trajectories
``restarts``    several trainings from their seeds, the best kept on validation trajectories
``train``       :func:`train_observer`, the entry point over the steps above
``checkpoint``  :func:`load_observer`
``regress``     :class:`RegressionKKL`: fixed filters ``ż = Fz + Gy``, maps fitted by regression
==============  =============================================================================

The options and the variant table live below the stages, in :mod:`kkl_casadi.options`.
"""

from .checkpoint import load_observer
from .losses import kkl_losses, psi_kkl, psi_latent, psi_opt, sample_ball
from .maps import ScaledMLP
from .model import KKLModel, KKLObserver, build_model
from .noderen import LinearLatent, NodeREN, contraction_margin, ren_apply, ren_matrices
from ..options import VARIANTS
from ..options.stage2 import PRESETS
from .regress import (RegressionKKL, fit_regression_kkl, load_regression_kkl,
                      train_regression_kkl)
from .objective import LossContext, evaluate_losses
from .restarts import restart_seed, trajectory_score, validation_seed
from .train import train_observer

__all__ = ["KKLModel", "KKLObserver", "LinearLatent", "LossContext", "NodeREN", "PRESETS",
           "RegressionKKL",
           "ScaledMLP", "VARIANTS", "build_model", "contraction_margin", "evaluate_losses",
           "fit_regression_kkl", "kkl_losses", "load_observer", "load_regression_kkl",
           "train_regression_kkl",
           "psi_kkl", "psi_latent", "psi_opt", "ren_apply", "ren_matrices", "restart_seed",
           "sample_ball", "train_observer", "trajectory_score", "validation_seed"]
