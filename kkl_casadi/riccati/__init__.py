"""Stage 1 — the inverse information matrix ``P̂⁻¹(x)`` from the inverse PDRE (eq:P_residual).

==================  =========================================================================
module              what it computes
==================  =========================================================================
``network``         :class:`InfoInvNet` (SPD by construction), :class:`ConstantInfoInv`
``pdre``            the residual ϱ(x) (:func:`pdre_residual`, :func:`pdre_terms`)
``equilibria``      linearization, detectability and filter ARE at equilibria
``targets``         Riccati targets Π integrated along characteristics (supervision)
``view``            the system as stage 1 sees it (the input frozen, on ``domain × U``)
``problem``         the least-squares problem bound once, the network's initialisation
``compat``          checkpoints written before an option existed
``train``           :func:`train_info_inv` → :class:`Stage1Result`
``polish``          L-BFGS / Levenberg–Marquardt polish after Adam (``gram``: J Jᵀ factors)
``metrics``         :func:`stage1_metrics` (the ``stage1`` block of metrics.json)
``checkpoint``      :func:`load_info_inv`
``oracle``          independent scipy oracle: Π integrated along characteristics
==================  =========================================================================

The options live below the stages, in :mod:`kkl_casadi.options` (:data:`PRESETS` re-exported).
"""

from .checkpoint import CHECKPOINT_NAME, KIND, METRICS_NAME, load_info_inv
from .equilibria import (EquilibriumInfo, are_residual_floor, detectable_equilibria,
                         equilibrium_info, is_detectable)
from .metrics import stage1_metrics
from .network import ConstantInfoInv, InfoInvNet
from .oracle import compare_to_characteristics, exact_info_inv, info_inv_along_characteristic
from .pdre import pdre_residual, pdre_rho, pdre_terms
from ..options.stage1 import PRESETS
from .targets import riccati_targets
from .train import Stage1Result, train_info, train_info_inv

__all__ = ["CHECKPOINT_NAME", "ConstantInfoInv", "EquilibriumInfo", "InfoInvNet", "KIND",
           "METRICS_NAME", "PRESETS", "Stage1Result", "are_residual_floor",
           "compare_to_characteristics",
           "detectable_equilibria", "equilibrium_info", "exact_info_inv",
           "info_inv_along_characteristic", "is_detectable", "load_info_inv", "pdre_residual",
           "pdre_rho", "pdre_terms", "riccati_targets", "stage1_metrics", "train_info",
           "train_info_inv"]
