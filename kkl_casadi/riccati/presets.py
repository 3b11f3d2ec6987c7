"""Stage-1 presets: the table of training options of :func:`~.train.train_info`.

``smoke`` is a plumbing check (seconds, untrained); ``quick`` fits in a few CPU minutes per R;
``paper`` follows the paper's N = 5·10⁴ samples with a Levenberg–Marquardt polish.  Why the
values are what they are, with the measurements: docs/results.md (stage 1).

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

from typing import Any

import torch

_COMMON = dict(lr=3e-3, lr_min=1e-5, eq_weight=10.0, anchor=True, ref_are=True, grow=0.0,
               dtype="float64", res_norm=1.0, sup_weight=1.0, sup_n=20_000, sup_T=20.0,
               sup_dt=0.02, sup_tol=1e-2, polish_iters=0, polish_n=10_000, polish_sup=10.0,
               polish_chunk=100, polish_history=50, polish_method="lbfgs", lm_mu=1e-3,
               lm_rows=1000, lm_sup_rows=500, lm_max_rows=0, lm_gram="float64",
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

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
