"""Stage 2 — the contracting, locally optimal KKL observer (paper §5).

==============  =============================================================================
module          what it computes
==============  =============================================================================
``noderen``     contracting NodeREN ``φ̂(z, y)`` and the fixed linear latent ``ż = Dz + Fy``
``maps``        the maps ``T̂``, ``τ̂`` (scaled MLPs)
``losses``      ``ℓ_pde``, ``ℓ_inv``, ``ℓ_opt`` (eq:loss_L) and the gains Ψ̂_KKL, ψ̂, Ψ̂_opt
``model``       :class:`KKLModel`, :class:`KKLObserver`, :func:`build_model`
``presets``     the documented tables :data:`VARIANTS`, :data:`PRESETS`
``train``       :func:`train_observer`, :func:`evaluate_losses`
``checkpoint``  :func:`load_observer`
``regress``     :class:`RegressionKKL`: fixed filters ``ż = Fz + Gy``, maps fitted by regression
==============  =============================================================================
"""

from .checkpoint import load_observer
from .losses import kkl_losses, psi_kkl, psi_latent, psi_opt, sample_ball
from .maps import ScaledMLP
from .model import KKLModel, KKLObserver, build_model
from .noderen import LinearLatent, NodeREN, contraction_margin, ren_apply, ren_matrices
from .presets import PRESETS, VARIANTS
from .regress import RegressionKKL, fit_regression_kkl, load_regression_kkl
from .train import evaluate_losses, train_observer

__all__ = ["KKLModel", "KKLObserver", "LinearLatent", "NodeREN", "PRESETS", "RegressionKKL",
           "ScaledMLP", "VARIANTS", "build_model", "contraction_margin", "evaluate_losses",
           "fit_regression_kkl", "kkl_losses", "load_observer", "load_regression_kkl",
           "psi_kkl", "psi_latent", "psi_opt", "ren_apply", "ren_matrices", "sample_ball",
           "train_observer"]
