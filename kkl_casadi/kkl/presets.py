"""Stage-2 variants and presets: the documented tables (:data:`VARIANTS`, :data:`PRESETS`).
"""

from __future__ import annotations

import logging
from typing import Any

import torch

from ..errors import ConfigError

log = logging.getLogger(__name__)
Tensor = torch.Tensor


VARIANTS = {
    "opt": {"name": "kkl_opt", "latent": "noderen", "l_opt": "paper"},
    "opt_latent": {"name": "kkl_opt_latent", "latent": "noderen", "l_opt": "latent"},
    "contract": {"name": "kkl_contract", "latent": "noderen", "l_opt": None},
    "heuristic": {"name": "kkl_heuristic", "latent": "linear", "l_opt": None},
}

_COMMON = {
    "nz": None,              # None -> 2 nx (the paper's benchmarks)
    "rate": 0.1,             # certified NodeREN contraction rate
    "eps": 1e-3,
    "affine_injection": True,  # measured better on Test M (module docstring)
    "poles": "bessel",       # heuristic variant: "bessel", "butterworth" or a list of poles
    "pole_scale": 1.0,
    "radius": 0.1,           # r of the ball B_r(T̂(x)) for ℓ_opt (and of δy, gain term)
    "w_gain": 10.0,          # weight of the measurement-gain term of the latent ℓ_opt
    "w_pde": 1.0, "w_inv": 1.0, "w_opt": 1.0,
    "lr_min_ratio": 0.05,    # cosine decay to lr * lr_min_ratio
    "warmup": 0.05,          # linear lr warm-up over this fraction of the iterations
    "init_scale": 0.5,
    "skip": True,            # linear skip path in T̂ and τ̂ (ScaledMLP)
    "grad_clip": 10.0,
}

#: Training presets. ``smoke``: seconds (tests); ``quick``: VdP, all four variants within a
#: few CPU minutes; ``paper``: the paper's N = 5·10⁴ points of the domain, ~10 CPU minutes per
#: variant with ℓ_opt on 2 cores.  Measured on VdP (R = 1, benchmarks/bench_pipeline.py, Test M
#: RMSE of kkl_opt_latent / kkl_opt, EKF 0.064), with the Adam-only stage 1 of that time: quick
#: with 1500 iterations 0.184 / 0.234, with 4000 0.091 / 0.166; paper (6000 iterations at batch
#: 512, paper stage 1) 0.068 / 0.106.  With the Adam + L-BFGS stage 1, quick: 0.097 / 0.148.
#: Paper, 6000 → 12000 iterations (LM stage 1, gain term; bench_pipeline.py, Test-M RMSE of
#: kkl_opt_latent / EKF): VdP 1.169 → 1.121, Duffing 1.283 → 1.081 — at 6000 iterations ℓ_pde
#: and ℓ_inv were still falling and their misfit was Duffing's bias.
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(_COMMON, n_train=256, n_val=128, iters=30, batch=64, lr=3e-3, hidden=16,
                  layers=2, nq=8, val_every=15, ckpt_every=15, dtype="float64"),
    "quick": dict(_COMMON, n_train=5000, n_val=1000, iters=4000, batch=256, lr=3e-3,
                  hidden=32, layers=2, nq=16, val_every=500, ckpt_every=500, dtype="float32"),
    "paper": dict(_COMMON, n_train=50000, n_val=5000, iters=12000, batch=512, lr=1e-3,
                  hidden=64, layers=3, nq=32, val_every=1000, ckpt_every=500,
                  dtype="float32"),
}

#: ``w_gain`` (weight of the measurement-gain term of the latent ℓ_opt,
#: :func:`~kkl_casadi.kkl_losses.kkl_losses`): 10 was the best of 1, 10, 30, 100 on VdP
#: (paper preset then with 6000 iterations, seed 0) in exploratory runs; larger values fit
#: ℓ_pde / ℓ_inv worse and Test W suffers.  Benchmark printouts at 6000 iterations: VdP Test-M
#: RMSE / EKF 1.238 without the term, 1.169 with it (``bench_pipeline.py``); Duffing, where the
#: gap was the bias of ℓ_pde / ℓ_inv and moved with the stage-2 seed, 1.178 / 1.740 (seeds 0 / 1)
#: without, 1.283 / 1.590 with (``bench_stage2.py gain``).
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
