"""Stage 1 training: :func:`train_info_inv` fits ``P̂⁻¹(x; θ_P)`` to the inverse PDRE.

The steps: the options (:func:`kkl_casadi.options.resolve_stage1_options`); the least-squares
problem bound once (:class:`.problem.Problem`) and the SPD network about its reference matrix
(:func:`.problem.init_model`); the resumable training state (:class:`_Run`, older checkpoints
through :mod:`.compat`); :func:`_adam_phase`, then the polish (:func:`_polish_phase`: L-BFGS or
Levenberg–Marquardt, :mod:`.polish`); :func:`_finish`, the best weights in float64 and
:func:`~.metrics.stage1_metrics` on a held-out sample, returned as a :class:`Stage1Result`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from ..errors import CheckpointError, DataError
from ..seeding import check_seed, generator, no_global_rng
from ..storage import atomic_write_json, load_checkpoint, save_checkpoint
from ..weights import check_weights
from .checkpoint import CHECKPOINT_NAME, KIND, METRICS_NAME
from .metrics import stage1_metrics
from .network import InfoInvNet
from .pdre import pdre_terms
from .polish import _lbfgs_chunks, _lm_chunks, _polish

from .._deprecation import warn_once, warn_renamed_keyword
from ..options import torch_dtype
from ..options.stage1 import lm_sizes, resolve_stage1_options
from .compat import as_trained, saved_metrics
from .problem import _EPOCH_PERM, _SUP_PERM, Problem, init_model

log = logging.getLogger(__name__)
Tensor = torch.Tensor

__all__ = ["Stage1Result", "train_info", "train_info_inv"]


class Stage1Result(NamedTuple):
    """What :func:`train_info_inv` returns (unpacks as ``info_inv, metrics``).

    Attributes
    ----------
    info_inv : InfoInvNet
        The trained ``P̂⁻¹`` (float64, eval mode, CPU; ``.meta`` the checkpoint metadata).
    metrics : dict
        The ``stage1`` block of metrics.json (:func:`~.metrics.stage1_metrics`, measured on
        ``n_val`` held-out samples that neither trained nor selected the weights) plus
        ``train_seconds``, ``epochs_run``, ``best_epoch``, ``best_val_loss`` (the validation
        loss that chose the weights), ``completed``, ``preset``, ``seed``, ``dtype``, ``Q``,
        ``R``, ``system``, ``n_train``, ``traj_fraction``, ``traj_horizon``, ``traj_speed``,
        ``val_metric``, ``lm_max_rows``, ``lm_solver``, ``lm_cg_iters``, ``lm_cg_rtol``,
        ``lm_step_samples`` (residual and target samples of one LM step, :func:`lm_sizes`),
        ``lm_cg_products`` (CG iterations of the matrix-free LM steps, 0 otherwise),
        ``riccati_targets`` (``n``, ``valid``, ``from_eq``) and ``polish_evals``.
    """

    info_inv: InfoInvNet
    metrics: dict


def _meta(system, Qn, Rn, cfg, seed, net_cfg) -> dict:
    meta = {"system": getattr(system, "name", "?"),
            "fingerprint": str(getattr(system, "fingerprint", "")),
            "nx": int(system.nx), "ny": int(system.ny),
            "Q": Qn.tolist(), "R": Rn.tolist(), "architecture": net_cfg,
            "preset": cfg, "seed": int(seed)}
    if getattr(system, "nu", 0):  # P̂⁻¹(x, u): the joint point (x, u) is the input
        meta["nu"] = int(system.nu)
        meta["input_domain"] = [np.asarray(b, float).tolist() for b in system.input_domain]
    return meta


class _Run:
    """The resumable state of one training: counters, best weights, optimizers, checkpoint."""

    def __init__(self, model, cfg, meta, out):
        self.model, self.cfg, self.meta = model, cfg, meta
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
        self.state = {"epoch": 0, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0,
                      "seconds": 0.0, "history": [], "completed": False, "adam_done": False,
                      "polish_evals": 0, "polish_done": False, "polish_history": [],
                      "lm_mu": None, "lm_cg_products": 0}
        self.lbfgs_state = None
        self.best_sd = copy.deepcopy(model.state_dict())
        self.ckpt = Path(out) / CHECKPOINT_NAME if out is not None else None

    def resume(self) -> None:
        """Continue from the checkpoint (refused if made for another system, Q, R, preset,
        architecture or seed)."""
        if self.ckpt is None or not self.ckpt.exists():
            return
        expect = {k: self.meta[k] for k in ("fingerprint", "system", "nx", "Q", "R",
                                            "architecture", "seed")}
        meta, saved = load_checkpoint(self.ckpt, KIND, expect=expect)
        new = json.loads(json.dumps(self.meta["preset"]))  # as recorded (lists, not tuples)
        old = as_trained(meta.get("preset") or {}, new, self.meta["nx"])
        if old != new:
            diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
            raise CheckpointError(f"{self.ckpt} was trained with other stage-1 options "
                                  f"({', '.join(diff)}); use another --out directory or "
                                  "retrain")
        try:
            self.state.update(saved["train"]["state"])
            if self.state["adam_done"]:
                self.model.double()  # the polish runs in float64 (see _polish)
            self.model.load_state_dict(saved["train"]["model_current"])
            self.model.restore_buffers()
            self.opt.load_state_dict(saved["train"]["optimizer"])
            self.lbfgs_state = saved["train"].get("lbfgs")
            self.best_sd = saved["model"]
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{self.ckpt} cannot be resumed: {exc}; delete it or pass "
                                  "resume=False to start afresh") from exc
        if self.state["completed"]:  # e.g. what a --jobs worker trained: nothing is redone
            log.debug("stage 1: loaded the finished training in %s", self.ckpt)
        else:
            log.info("stage 1: resuming the training in %s at epoch %d", self.ckpt,
                     self.state["epoch"])

    def save(self, completed: bool, lbfgs=None) -> None:
        if self.ckpt is None:
            return
        self.state["completed"] = completed
        train = {"model_current": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                 "state": dict(self.state)}
        if lbfgs is not None:
            train["lbfgs"] = lbfgs.state_dict()
        save_checkpoint(self.ckpt, KIND, self.meta, {"model": self.best_sd, "train": train})


def _lr_at(cfg, it: int, total_it: int) -> float:
    """Cosine learning rate from ``lr`` to ``lr_min`` over all iterations."""
    return cfg["lr_min"] + 0.5 * (cfg["lr"] - cfg["lr_min"]) * (
        1 + math.cos(math.pi * it / max(1, total_it)))


def _adam_epoch(problem: Problem, run: _Run, ep: int, n_it: int, total_it: int, grow) -> float:
    """One Adam epoch over shuffled mini-batches; returns the mean training loss."""
    cfg, model, opt, seed = problem.cfg, run.model, run.opt, problem.seed
    grow_c, grow_it = grow
    model.train()
    perm = torch.randperm(cfg["n_train"], generator=generator(seed, mult=_EPOCH_PERM,
                                                              offset=ep))
    sperm = sup_bs = None
    if problem.sup_x is not None:
        n_sup = problem.sup_x.shape[0]
        sperm = torch.randperm(n_sup, generator=generator(seed, mult=_SUP_PERM, offset=ep))
        sup_bs = max(1, math.ceil(n_sup / n_it))
    tot = 0.0
    for i in range(n_it):
        it = ep * n_it + i
        lr = _lr_at(cfg, it, total_it)
        for pg in opt.param_groups:
            pg["lr"] = lr
        xb = problem.x_tr_d[perm[i * cfg["batch"]:(i + 1) * cfg["batch"]].to(problem.dev)]
        if grow_c is not None and it < grow_it:
            # curriculum: the sampled box grows from 10 % to 100 % about the equilibrium
            # (characteristics leave the equilibrium, so the solution is built outward)
            alpha = 0.1 + 0.9 * it / grow_it
            xb = grow_c + alpha * (xb - grow_c)
        idx_sup = None if sperm is None else \
            sperm[(i * sup_bs) % problem.sup_x.shape[0]:][:sup_bs].to(problem.dev)
        opt.zero_grad(set_to_none=True)
        loss = problem.adam_loss(model, xb, idx_sup)
        if not torch.isfinite(loss):
            raise DataError(f"stage-1 loss became {loss.item()} at epoch {ep}: the residual "
                            "overflowed; shrink the domain or lower lr (f or the weights may "
                            "be too large for this domain)")
        loss.backward()
        opt.step()
        tot += float(loss.detach())
    return tot / n_it


def _adam_phase(problem: Problem, run: _Run, max_epochs: int, progress: bool) -> int:
    """Adam epochs with early stopping on the validation loss (best weights kept); returns
    the number of epochs run in this call."""
    from tqdm.auto import tqdm

    cfg, state = problem.cfg, run.state
    n_it = math.ceil(cfg["n_train"] / cfg["batch"])
    total_it = cfg["epochs"] * n_it
    grow_it = int(cfg["grow"] * total_it)
    grow_c = (torch.as_tensor(problem.fit[0].x, dtype=problem.x_tr_d.dtype, device=problem.dev)
              if (problem.fit and grow_it > 0) else None)
    stop = bool(state["completed"] or state["adam_done"])
    bar = tqdm(total=cfg["epochs"], initial=state["epoch"], disable=not progress or stop,
               desc=f"stage 1 {getattr(problem.system, 'name', '')}", unit="epoch",
               dynamic_ncols=True)
    t_start = time.perf_counter()
    done = 0
    while not stop and done < max_epochs:
        ep = state["epoch"]
        train_loss = _adam_epoch(problem, run, ep, n_it, total_it, (grow_c, grow_it))
        v = problem.val_loss(run.model)
        state["history"].append([ep, train_loss, v])
        state["epoch"] = ep + 1
        if v < state["best_val"]:
            state.update(best_val=v, best_epoch=ep, bad_epochs=0)
            run.best_sd = copy.deepcopy(run.model.state_dict())
        else:
            state["bad_epochs"] += 1
        done += 1
        bar.update(1)
        bar.set_postfix(train=f"{train_loss:.3g}", val=f"{v:.3g}")
        log.debug("epoch %d train %.4g val %.4g", ep, train_loss, v)
        if state["bad_epochs"] >= cfg["patience"]:
            log.info("stage 1: early stop at epoch %d (best %d)", ep, state["best_epoch"])
            if state["best_epoch"] < 0.1 * cfg["patience"]:
                hint = (" (val_metric='relative' would weight the validation samples as "
                        "the training loss does)" if cfg["val_metric"] == "plain" else "")
                log.warning("stage 1: the validation loss was lowest at epoch %d and did "
                            "not improve in the %d epochs after it: the weights of epoch %d "
                            "are kept%s", state["best_epoch"], cfg["patience"],
                            state["best_epoch"], hint)
            stop = True
        state["seconds"] += time.perf_counter() - t_start
        t_start = time.perf_counter()
        if state["epoch"] % cfg["ckpt_every"] == 0:
            run.save(False)
    bar.close()
    state["adam_done"] = bool(stop or state["epoch"] >= cfg["epochs"])
    return done


def _polish_phase(problem: Problem, run: _Run, units, progress: bool):
    """The float64 polish after Adam (L-BFGS or LM, :func:`~.polish._polish`); returns the
    L-BFGS optimizer (its state goes into an unfinished checkpoint) or None."""
    cfg, state, model = problem.cfg, run.state, run.model
    model.double().restore_buffers()  # the polish runs in float64, whatever the Adam dtype
    problem.bind(torch.float64)
    x_po = problem.x_tr_d[:cfg["polish_n"]]
    terms = pdre_terms(problem.st, x_po, problem.Rt)  # fixed sample: f, A, CᵀR⁻¹C once
    if state["polish_evals"] == 0:
        model.load_state_dict(run.best_sd)  # start from the best Adam weights
        model.restore_buffers()
        state["lm_mu"] = cfg["lm_mu"]
    lbfgs = None
    if cfg["polish_method"] == "lm":
        n_res, n_sup = lm_sizes(cfg, problem.nx)
        if (n_res, n_sup) != (cfg["lm_rows"], cfg["lm_sup_rows"]):
            log.info("stage 1: LM steps on %d + %d samples instead of %d + %d (lm_max_rows=%d "
                     "Gram rows for nx=%d)", n_res, n_sup, cfg["lm_rows"], cfg["lm_sup_rows"],
                     cfg["lm_max_rows"], problem.nx)
        step = _lm_chunks(model, state, lambda k: problem.lm_rows(model, k, x_po, terms), cfg)
    else:
        step, lbfgs = _lbfgs_chunks(model, cfg, run.lbfgs_state,
                                    lambda: problem.polish_loss(model, x_po, terms))
    run.best_sd = _polish(model, run.best_sd, state, cfg, units, run=step,
                          save=lambda: run.save(False, lbfgs),
                          val_loss=lambda: problem.val_loss(model), progress=progress,
                          name=getattr(problem.system, "name", ""))
    return lbfgs


def _final_net(run: _Run) -> InfoInvNet:
    """The best weights as a float64 CPU network."""
    with no_global_rng():
        final = InfoInvNet(**run.meta["architecture"])
    final.load_state_dict({k: v.to(torch.float64).cpu() for k, v in run.best_sd.items()})
    final.restore_buffers()
    final.eval()
    final.meta = run.meta
    return final


def _finish(problem: Problem, run: _Run, cfg, seed, equilibria, completed, out
            ) -> Stage1Result:
    """The best weights as a float64 CPU network, and the metrics on held-out samples."""
    final = _final_net(run)
    # held out: drawn from their own stream, they neither trained nor selected the weights
    metrics = stage1_metrics(final, problem.system, problem.Qn, problem.Rn, x_val=None,
                             n_val=cfg["n_val"], grid=cfg["grid"], seed=seed,
                             equilibria=equilibria)
    state = run.state
    metrics.update({"train_seconds": float(state["seconds"]), "epochs_run": state["epoch"],
                    "best_epoch": state["best_epoch"], "best_val_loss": state["best_val"],
                    "completed": bool(completed), "preset": cfg["name"], "seed": int(seed),
                    "dtype": cfg["dtype"], "Q": problem.Qn.tolist(), "R": problem.Rn.tolist(),
                    "system": run.meta["system"], "n_train": cfg["n_train"],
                    "traj_fraction": cfg["traj_fraction"], "traj_horizon": cfg["traj_horizon"],
                    "traj_speed": cfg["traj_speed"], "val_metric": cfg["val_metric"],
                    "lm_max_rows": cfg["lm_max_rows"], "lm_solver": cfg["lm_solver"],
                    "lm_cg_iters": cfg["lm_cg_iters"], "lm_cg_rtol": cfg["lm_cg_rtol"],
                    "lm_step_samples": list(lm_sizes(cfg, problem.nx)),
                    "lm_cg_products": int(state.get("lm_cg_products", 0)),
                    "riccati_targets": problem.sup_info,
                    "polish_evals": int(state["polish_evals"])})
    if out is not None:
        atomic_write_json(Path(out) / METRICS_NAME, metrics)
    return Stage1Result(final, metrics)


def train_info_inv(system, Q: Any = 1.0, R: Any = 1.0, *, preset: str | Mapping = "quick",
               seed: int = 0, out: str | Path | None = None, device: str = "cpu",
               dtype: torch.dtype | str | None = None, progress: bool = True,
               resume: bool = True, equilibria: Sequence | None = None,
               options: Mapping | None = None, stop_after: int | None = None,
               overrides: Mapping | None = None) -> Stage1Result:
    """Train ``P̂⁻¹(x; θ_P)`` by minimising eq:optimization_P (+ ARE and supervised terms).

    Loss per mini-batch ``B`` (``B_s`` a batch of Riccati targets, :func:`riccati_targets`):

    .. math::  \\frac{1}{|B| \\|Q\\|_F^2} \\sum_{x \\in B} ω(x)^{-2p} \\|ϱ(x)\\|_F^2
               + w_{eq} \\sum_{x_e} \\frac{\\|\\hat P^{-1}(x_e) - S_e\\|_F^2}{\\|S_e\\|_F^2}
               + \\frac{w_{sup}}{|B_s|} \\sum_{(x, Π) \\in B_s}
                 \\frac{\\|\\hat P^{-1}(x) - Π\\|_F^2}{\\|Π\\|_F^2}

    with the detached scale ``ω = 1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ + ‖L_f P̂⁻¹‖)/‖Q‖`` and
    ``p = res_norm``, over ``n_train`` uniform samples of ``system.domain`` (eq:dataset; the
    share ``traj_fraction`` of them, and of the targets' starts, along the plant's trajectories),
    Adam, cosine learning rate per iteration, early stopping on a fresh validation set (best
    weights kept); then, with ``polish_iters > 0``, a float64 polish of the same loss with
    ``p = 0`` and ``w_sup = polish_sup``: full-batch L-BFGS (``polish_method="lbfgs"``) or
    subsampled Levenberg–Marquardt steps (``"lm"``, the paper preset).  Early
    stopping (and the choice of the best weights in the polish) uses the plain mean
    ``‖ϱ‖²/‖Q‖²`` (+ ARE term) on the validation set, the quantity reported as
    ``pdre_residual_rel``.

    For a system with known inputs the network is ``P̂⁻¹(x, u)``, sampled on
    ``domain × input_domain`` and trained on the PDRE with the input frozen (the quasi-static
    approximation, :mod:`kkl_casadi.riccati.view`); the equilibria are those of the system
    frozen at the centre of ``input_domain``.

    Parameters
    ----------
    system : SymbolicSystem
    Q, R : weights (Q ⪰ 0, R ≻ 0; scalars mean multiples of I).
    preset : "smoke" | "quick" | "paper" | dict
        See :data:`kkl_casadi.options.STAGE1_PRESETS`; a dict updates "quick".
    seed : int
        Any non-negative integer. Seeds data, initialisation and shuffling (same seed → same
        numbers on CPU); torch's global RNG is not touched.
    out : path, optional
        Directory for ``info_inv.pt`` (checkpoint, kind "info_inv") and ``stage1.json``.
    device : str
    dtype : torch dtype or "float32"/"float64", optional
        Training dtype (default: the preset's). Metrics are always computed in float64.
    progress : bool
        tqdm progress bar.
    resume : bool
        Continue from ``out/info_inv.pt`` if present (refused if made for another system,
        Q, R, preset or seed); ``False`` starts afresh and overwrites it.
    equilibria : sequence of points, optional
        Replaces ``system.equilibria()`` (with inputs: states of the system frozen at the
        centre of ``input_domain``).
    options : dict, optional
        Preset entries to change (e.g. ``{"epochs": 10}``), applied after the plant's
        ``system.stage1_options``.
    stop_after : int, optional
        Run at most this many units in this call (Adam epochs, then polish chunks of
        ``polish_chunk`` iterations), then checkpoint and return (resumable).
    overrides : dict, optional
        Deprecated name of ``options`` (until 0.3.0).

    Returns
    -------
    Stage1Result
        ``(info_inv, metrics)``: the float64 CPU network and the ``stage1`` metrics, the
        residual measured on held-out samples (see :class:`Stage1Result`).

    Raises
    ------
    ConfigError, DataError, CheckpointError
    """
    # the preset, under the plant's own defaults (SymbolicSystem(stage1_options=...)), under
    # the caller's overrides
    if overrides is not None:
        warn_renamed_keyword("overrides", "options", "train_info_inv")
        options = overrides if options is None else {**overrides, **options}
    cfg = resolve_stage1_options(preset, dict(getattr(system, "stage1_options", None) or {},
                                              **(options or {})), dtype)
    seed = check_seed(seed)
    Qn, Rn = check_weights(Q, R, int(system.nx), int(system.ny))
    t_setup = time.perf_counter()
    problem = Problem(system, Qn, Rn, cfg, seed, equilibria, device)
    model = init_model(problem, cfg, seed)
    meta = _meta(system, Qn, Rn, cfg, seed, model.config())
    model = model.to(device=problem.dev, dtype=torch_dtype(cfg["dtype"]))
    run = _Run(model, cfg, meta, out)
    if resume:
        run.resume()
    if run.state["completed"]:
        saved = saved_metrics(out, cfg, seed, Qn, Rn, problem.nx)
        if saved is not None:  # a finished run: nothing to train or to measure again
            return Stage1Result(_final_net(run), saved)
    problem.prepare_targets()
    problem.bind(torch_dtype(cfg["dtype"]) if not run.state["adam_done"] else torch.float64)
    if not run.state["completed"]:  # reloading a finished run costs it no training time
        run.state["seconds"] += time.perf_counter() - t_setup

    max_epochs = cfg["epochs"] - run.state["epoch"]
    if stop_after is not None:
        max_epochs = min(max_epochs, int(stop_after))
    epochs_done = _adam_phase(problem, run, max_epochs, progress)
    lbfgs = None
    if run.state["adam_done"] and cfg["polish_iters"] > 0 and not run.state["polish_done"]:
        units = None if stop_after is None else int(stop_after) - epochs_done
        lbfgs = _polish_phase(problem, run, units, progress)
    completed = run.state["adam_done"] and (cfg["polish_iters"] <= 0
                                            or run.state["polish_done"])
    run.save(completed, None if completed else lbfgs)
    return _finish(problem, run, cfg, seed, equilibria, completed, out)


def train_info(*args, **kwargs) -> Stage1Result:
    """Deprecated name of :func:`train_info_inv` (until 0.3.0)."""
    warn_once("fn:train_info", "train_info is spelled train_info_inv since kkl-casadi 0.2.0")
    return train_info_inv(*args, **kwargs)
