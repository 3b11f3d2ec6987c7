"""Stage 2 training: :func:`train_observer` on ``ℓ_pde + ℓ_inv + ℓ_opt`` (eq:loss_L).

The steps: the options (:func:`kkl_casadi.options.resolve_stage2_options`), the provenance of
the frozen ``P̂⁻¹`` (:func:`.run.check_provenance`), one resumable training
(:class:`.run.TrainingRun`, :func:`.run.train_run`: Adam on mini-batches of eq:loss_L, then
Levenberg–Marquardt steps, :mod:`.polish`), or with ``restarts`` > 1 several and the best on
validation data (:func:`.restarts.best_restart`), and the final metrics and files
(:func:`.run.finish_run`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

from torch import nn

from .._deprecation import warn_renamed_keyword
from ..device import resolve_device
from ..errors import ConfigError
from ..options import canonical_variant
from ..options.stage2 import resolve_stage2_options
from ..seeding import check_seed
from ..weights import check_weights
from .objective import evaluate_losses, selection_loss
from .restarts import best_restart, restart_seed, trajectory_score, validation_seed
from .run import Stage2Result, TrainingRun, check_provenance, finish_run, train_run

__all__ = ["Stage2Result", "evaluate_losses", "restart_seed", "selection_loss",
           "train_observer", "trajectory_score", "validation_seed"]


def train_observer(system, info_inv: nn.Module, Q, R, *, variant: str, preset: str = "quick",
                   seed: int = 0, out=None, device: str = "cpu", progress: bool = True,
                   resume: bool = True, options: Mapping[str, Any] | None = None,
                   config: Mapping[str, Any] | None = None) -> Stage2Result:
    """Train a stage-2 KKL observer (eq:loss_L) with the frozen stage-1 ``P̂⁻¹``.

    ``iters`` Adam steps on mini-batches, then ``lm_steps`` Levenberg–Marquardt steps on the
    residuals of the same loss (:mod:`.polish`; the preset's ``lm_steps``, 0 to skip).  With
    ``restarts`` = k > 1 this is done from k seeds and the best of them on validation data is
    returned (``restart_select``, ``metrics["restart"]``; docs/design.md §8).

    For a system with known inputs the samples are joint points ``(x, u)`` of ``domain ×
    input_domain`` and the observer is ``ż = φ̂(z, y, u)``, ``x̂ = τ̂(z)`` with a static
    ``T̂(x)``: eq:loss_L pointwise in ``(x, u)`` (ℓ_pde ``= |∂T̂/∂x f(x, u) − φ̂(T̂(x), h(x, u),
    u)|²``, Ψ̂_opt(x, u) with ``P̂⁻¹(x, u)``); the NodeREN's certificate holds for every input.

    Parameters
    ----------
    system : SymbolicSystem
    info_inv : nn.Module
        ``x (..., nx) -> P̂⁻¹(x) (..., nx, nx)``, frozen (its parameters are not trained); with
        inputs ``(x, u) (..., nx + nu) -> P̂⁻¹(x, u)`` (stage 1 with the input frozen).
        A network from :func:`~kkl_casadi.riccati.load_info_inv` must have been trained for
        this system, Q and R (refused otherwise).
    Q, R : scalar, diagonal or matrix
        Process / measurement weights (R enters Ψ̂_opt = P̂⁻¹CᵀR⁻¹C; both are recorded).
    variant : {"kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic"}
        See :data:`kkl_casadi.options.VARIANTS` (the 0.1 spellings ``"opt"``, … warn and work).
    preset : {"smoke", "quick", "paper"}
        See :data:`kkl_casadi.options.STAGE2_PRESETS`.
    seed : int
        Any non-negative integer.  Seeds the dataset, the initialisation and every
        minibatch / ball sample; torch's global RNG is not touched.
    out : path-like, optional
        Directory for ``observer_<variant>.pt`` (kind ``"kkl_observer"``, atomic, resumable)
        and ``stage2_<variant>.json``.
    device : str
    progress : bool
        tqdm progress bar.
    resume : bool
        Continue from (or return) an existing checkpoint with matching metadata.
    options : mapping, optional
        Overrides of the preset entries (e.g. ``{"nz": 4, "rate": 0.05, "iters": 500}``),
        applied after the plant's ``system.stage2_options``.
    config : mapping, optional
        Deprecated name of ``options`` (until 0.3.0).

    Returns
    -------
    Stage2Result
        ``(observer, metrics)``; see :class:`Stage2Result`.

    Raises
    ------
    ConfigError, DataError, CheckpointError
    """
    variant = canonical_variant(variant)
    if config is not None:
        warn_renamed_keyword("config", "options", "train_observer")
        options = config if options is None else {**config, **options}
    if not isinstance(info_inv, nn.Module):
        raise ConfigError("info_inv must be an nn.Module x (..., nx) -> P̂⁻¹ (..., nx, nx) "
                          "(with known inputs (x, u) (..., nx + nu) -> P̂⁻¹(x, u))")
    n_in = getattr(info_inv, "n_in", None)
    want = int(system.nx) + int(getattr(system, "nu", 0) or 0)
    if n_in is not None and n_in != want:
        raise ConfigError(f"info_inv takes inputs of size {n_in}, {system.name} needs {want} "
                          "(the state, and the known input when the system has one): train "
                          "stage 1 for this system")
    # the preset, under the plant's own defaults (SymbolicSystem(stage2_options=...)), under
    # the caller's overrides
    cfg = resolve_stage2_options(preset, dict(getattr(system, "stage2_options", None) or {},
                                              **(options or {})))
    seed = check_seed(seed)
    Qm, Rm = check_weights(Q, R, system.nx, system.ny)
    check_provenance(info_inv, system, Qm, Rm)
    dev = resolve_device(device)
    info = copy.deepcopy(info_inv).to(dev)
    for p in info.parameters():
        p.requires_grad_(False)
    info.eval()
    run = TrainingRun(system, info, Qm, Rm, variant, preset, seed, cfg, out, dev)
    if resume:
        run.resume()
    if cfg["restarts"] > 1 and run.start < run.total:
        best_restart(run, system, info, Qm, Rm, preset, out, dev, progress, resume)
    else:
        train_run(run, progress)
    return finish_run(run, info, preset)
