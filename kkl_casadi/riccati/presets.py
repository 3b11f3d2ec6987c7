"""Stage-1 presets: the documented table of training options (see :data:`PRESETS`).
"""

from __future__ import annotations

import logging
from typing import Any

import torch

log = logging.getLogger(__name__)
Tensor = torch.Tensor


#: Training presets.  ``n_train``/``n_val``: uniform samples of the domain (eq:dataset);
#: ``epochs``, ``batch``; cosine learning rate ``lr`` → ``lr_min`` over all iterations;
#: ``patience``: early stopping on the validation loss (epochs); ``eq_weight``: weight of the
#: ARE penalty at detectable equilibria; ``anchor``: hard constraint P̂⁻¹(x_eq) = S at the
#: first detectable equilibrium (see :class:`InfoInvNet`); ``ref_are``: parametrise around that
#: S; ``grow``: fraction of the iterations over which the sampled box grows from 10 % to 100 %
#: about the equilibrium (curriculum that follows the characteristics outward); ``hidden``:
#: MLP widths; ``dtype``: training dtype; ``grid``: points per axis for λ_min;
#: ``res_norm``: exponent p of the per-sample weight ``(1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ +
#: ‖L_f P̂⁻¹‖)/‖Q‖)^(−2p)`` (detached) on ‖ϱ‖² (0: plain mean square, 1: relative residual), so
#: that the large-|A| corners do not dominate; ``sup_weight``: weight of the supervised term
#: ``‖P̂⁻¹ − Π‖²/‖Π‖²`` on ``sup_n`` targets Π from :func:`riccati_targets` (``sup_T``,
#: ``sup_dt``, ``sup_tol`` its ``T``, ``dt``, ``tol``).  Measured on VdP (quick, R = 1, seed 0;
#: benchmarks/bench_stage1.py): without supervision the interior error against the
#: characteristics oracle was 18–22 %, with it 1–6 %.  Polish after Adam (in float64 whatever
#: ``dtype``) on the *plain* mean ‖ϱ‖²/‖Q‖² over the first ``polish_n`` training samples (the
#: reported metric, eq:optimization_P) + the ARE term + ``polish_sup`` × the supervised term,
#: validated and checkpointed every ``polish_chunk`` iterations; ``polish_iters`` iterations
#: (0: none) of ``polish_method``: ``"lbfgs"`` — full-batch L-BFGS function evaluations,
#: strong-Wolfe line search, ``polish_history`` curvature pairs; ``"lm"`` — Levenberg–Marquardt
#: steps (:mod:`kkl_casadi.least_squares`), each on ``lm_rows`` random polish samples and
#: ``lm_sup_rows`` random Riccati targets, damping from ``lm_mu``, the Gram matrix J Jᵀ formed in
#: ``lm_gram`` from the layer factors (:mod:`kkl_casadi.info_gram`).  Adam with the relative
#: weight finds the shape of the solution (interior, λ_min); the polish removes the residual
#: where |A| is large, which mini-batch Adam on the plain mean does not do without spoiling the
#: interior.  Gauss–Newton uses the least-squares structure that L-BFGS sees only through the
#: gradient: VdP R = 1, paper preset, residual 1.29e-3 with 80 LM steps of 1500 + 250 rows,
#: 1.66e-3 with 60 steps of 1000 + 500, 2.97e-3 with the earlier 3500 L-BFGS evaluations
#: (benchmarks/bench_stage1.py, README).  The steps on random subsets plateau at a noise floor
#: set by the subset size (more residual rows per step: lower floor).  A step has fewer rows
#: than weights, so it nearly interpolates its subset: drawn from only 5000 polish samples the
#: steps kept re-fitting the same points, and with ``polish_sup`` = 10 the supervised rows held
#: the residual back; the paper preset draws from 20 000 samples with ``polish_sup`` = 1
#: (VdP / Duffing R = 1: 1.29e-3 / 1.63e-3 before, 8.87e-4 / 9.71e-4 after; the interior
#: error stays below 1 %).
_COMMON = dict(lr=3e-3, lr_min=1e-5, eq_weight=10.0, anchor=True, ref_are=True, grow=0.0,
               dtype="float64", res_norm=1.0, sup_weight=1.0, sup_n=20_000, sup_T=20.0,
               sup_dt=0.02, sup_tol=1e-2, polish_iters=0, polish_n=10_000, polish_sup=10.0,
               polish_chunk=100, polish_history=50, polish_method="lbfgs", lm_mu=1e-3,
               lm_rows=1000, lm_sup_rows=500, lm_gram="float64")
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
                  polish_sup=1.0, lm_rows=1500, lm_sup_rows=250, lm_gram="float32"),
}

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
