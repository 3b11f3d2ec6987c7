"""Stage 1 training: :func:`train_info` fits ``P̂⁻¹`` to the inverse PDRE.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import CheckpointError, ConfigError, DataError
from ..storage import atomic_write_json, load_checkpoint, save_checkpoint
from ..weights import check_weights
from .checkpoint import CHECKPOINT_NAME, KIND, METRICS_NAME
from .equilibria import detectable_equilibria
from .metrics import _batched, _check_system_on, _grid, _grid_size, stage1_metrics
from .network import InfoInvNet, _as_domain
from .pdre import pdre_residual, pdre_rho, pdre_terms
from .polish import _lbfgs_chunks, _lm_chunks, _polish
from .presets import _DTYPES, PRESETS
from .targets import riccati_targets

log = logging.getLogger(__name__)
Tensor = torch.Tensor


def _resolve_preset(preset: str | Mapping, overrides: Mapping | None) -> dict:
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        cfg = dict(PRESETS[preset], name=preset)
    elif isinstance(preset, Mapping):
        cfg = dict(PRESETS["quick"], name="custom")
        cfg.update(preset)
    else:
        raise ConfigError(f"preset must be a name or a dict, got {preset!r}")
    for k, v in (overrides or {}).items():
        if k not in PRESETS["quick"]:
            raise ConfigError(f"unknown training option {k!r}; known: {sorted(PRESETS['quick'])}")
        cfg[k] = v
    for k in ("n_train", "n_val", "epochs", "batch", "grid", "ckpt_every"):
        if int(cfg[k]) < 1:
            raise ConfigError(f"{k} must be >= 1, got {cfg[k]}")
        cfg[k] = int(cfg[k])
    if cfg["dtype"] not in _DTYPES:
        raise ConfigError(f"dtype must be one of {sorted(_DTYPES)}, got {cfg['dtype']!r}")
    if not (cfg["lr"] > 0 and cfg["lr_min"] >= 0 and cfg["eq_weight"] >= 0):
        raise ConfigError("lr must be > 0, lr_min and eq_weight >= 0")
    if not (cfg["res_norm"] >= 0 and cfg["sup_weight"] >= 0 and 0 <= cfg["grow"] <= 1):
        raise ConfigError("res_norm and sup_weight must be >= 0 and grow in [0, 1]")
    cfg["sup_n"] = int(cfg["sup_n"])
    if cfg["sup_weight"] > 0 and (cfg["sup_n"] < 1 or not (cfg["sup_T"] > 0 and cfg["sup_dt"] > 0
                                                           and cfg["sup_tol"] > 0)):
        raise ConfigError("with sup_weight > 0, sup_n must be >= 1 and sup_T, sup_dt, sup_tol > 0")
    for k in ("polish_iters", "polish_n", "polish_chunk", "polish_history"):
        if int(cfg[k]) != cfg[k] or int(cfg[k]) < (0 if k == "polish_iters" else 1):
            raise ConfigError(f"{k} must be an integer >= {0 if k == 'polish_iters' else 1}, "
                              f"got {cfg[k]!r}")
        cfg[k] = int(cfg[k])
    if cfg["polish_n"] > cfg["n_train"]:
        raise ConfigError(f"polish_n={cfg['polish_n']} exceeds n_train={cfg['n_train']}: the "
                          "polish runs on a subset of the training samples")
    if not cfg["polish_sup"] >= 0:
        raise ConfigError(f"polish_sup must be >= 0, got {cfg['polish_sup']!r}")
    if cfg["polish_method"] not in ("lbfgs", "lm"):
        raise ConfigError(f"polish_method must be 'lbfgs' or 'lm', got {cfg['polish_method']!r}")
    for k in ("lm_rows", "lm_sup_rows"):
        if int(cfg[k]) != cfg[k] or int(cfg[k]) < 1:
            raise ConfigError(f"{k} must be an integer >= 1, got {cfg[k]!r}")
        cfg[k] = int(cfg[k])
    if cfg["lm_gram"] not in _DTYPES:
        raise ConfigError(f"lm_gram must be one of {sorted(_DTYPES)}, got {cfg['lm_gram']!r}")
    if not (cfg["lm_mu"] > 0 and math.isfinite(cfg["lm_mu"])):
        raise ConfigError(f"lm_mu must be a positive finite float, got {cfg['lm_mu']!r}")
    cfg["hidden"] = [int(h) for h in cfg["hidden"]]
    return cfg


def _reference(eqs, system_torch, x: Tensor, Qn: np.ndarray, Rn: np.ndarray) -> np.ndarray:
    """SPD reference for the network: S of the first detectable equilibrium, else a scalar
    guess ``s·I`` from the scalar Riccati balance ``q = s² c²/r`` (``s = √(q/γ)``, γ the mean
    of ``‖CᵀR⁻¹C‖``)."""
    for e in eqs:
        if e.S is not None:
            return e.S
    with torch.no_grad():
        Cx = system_torch.C(x[:2048]).double()
        G = Cx.transpose(-1, -2) @ torch.linalg.solve(torch.as_tensor(Rn), Cx)
        gam = float(torch.linalg.matrix_norm(G, ord=2).mean())
    q = float(np.linalg.norm(Qn, 2))
    nx = Qn.shape[0]
    s = math.sqrt(q / gam) if (q > 0 and gam > 0) else 1.0
    return s * np.eye(nx)


def _meta(system, Qn, Rn, cfg, seed, net_cfg) -> dict:
    return {"system": getattr(system, "name", "?"),
            "fingerprint": str(getattr(system, "fingerprint", "")),
            "nx": int(system.nx), "ny": int(system.ny),
            "Q": Qn.tolist(), "R": Rn.tolist(), "architecture": net_cfg,
            "preset": cfg, "seed": int(seed)}


def train_info(system, Q: Any = 1.0, R: Any = 1.0, *, preset: str | Mapping = "quick",
               seed: int = 0, out: str | Path | None = None, device: str = "cpu",
               dtype: torch.dtype | str | None = None, progress: bool = True,
               resume: bool = True, equilibria: Sequence | None = None,
               overrides: Mapping | None = None, stop_after: int | None = None
               ) -> tuple[InfoInvNet, dict]:
    """Train ``P̂⁻¹(x; θ_P)`` by minimising eq:optimization_P (+ ARE and supervised terms).

    Loss per mini-batch ``B`` (``B_s`` a batch of Riccati targets, :func:`riccati_targets`):

    .. math::  \\frac{1}{|B| \\|Q\\|_F^2} \\sum_{x \\in B} ω(x)^{-2p} \\|ϱ(x)\\|_F^2
               + w_{eq} \\sum_{x_e} \\frac{\\|\\hat P^{-1}(x_e) - S_e\\|_F^2}{\\|S_e\\|_F^2}
               + \\frac{w_{sup}}{|B_s|} \\sum_{(x, Π) \\in B_s}
                 \\frac{\\|\\hat P^{-1}(x) - Π\\|_F^2}{\\|Π\\|_F^2}

    with the detached scale ``ω = 1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ + ‖L_f P̂⁻¹‖)/‖Q‖`` and
    ``p = res_norm``, over ``n_train`` uniform samples of ``system.domain`` (eq:dataset),
    Adam, cosine learning rate per iteration, early stopping on a fresh validation set (best
    weights kept); then, with ``polish_iters > 0``, a float64 polish of the same loss with
    ``p = 0`` and ``w_sup = polish_sup``: full-batch L-BFGS (``polish_method="lbfgs"``) or
    subsampled Levenberg–Marquardt steps (``"lm"``, the paper preset; :data:`PRESETS`).  Early
    stopping (and the choice of the best weights in the polish) uses the plain mean
    ``‖ϱ‖²/‖Q‖²`` (+ ARE term) on the validation set, the quantity reported as
    ``pdre_residual_rel``.

    Parameters
    ----------
    system : SymbolicSystem
    Q, R : weights (Q ⪰ 0, R ≻ 0; scalars mean multiples of I).
    preset : "smoke" | "quick" | "paper" | dict
        See :data:`PRESETS`; a dict updates "quick".
    seed : int
        Seeds data, initialisation and shuffling (same seed → same numbers on CPU).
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
        Replaces ``system.equilibria()``.
    overrides : dict, optional
        Preset entries to change (e.g. ``{"epochs": 10}``).
    stop_after : int, optional
        Run at most this many units in this call (Adam epochs, then polish chunks of
        ``polish_chunk`` iterations), then checkpoint and return (resumable).

    Returns
    -------
    model : InfoInvNet (float64, eval mode, on CPU)
    metrics : dict
        :func:`stage1_metrics` plus ``train_seconds``, ``epochs_run``, ``best_epoch``,
        ``best_val_loss``, ``completed``, ``preset``, ``seed``, ``Q``, ``R``.

    Raises
    ------
    ConfigError, DataError, CheckpointError
    """
    from tqdm.auto import tqdm

    cfg = _resolve_preset(preset, overrides)
    if dtype is not None:
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ConfigError(f"dtype must be float32 or float64, got {dtype!r}")
            cfg["dtype"] = dtype
        elif dtype in (torch.float32, torch.float64):
            cfg["dtype"] = "float32" if dtype == torch.float32 else "float64"
        else:
            raise ConfigError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
    tdt = _DTYPES[cfg["dtype"]]
    if not isinstance(seed, (int, np.integer)):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    nx, ny = int(system.nx), int(system.ny)
    Qn, Rn = check_weights(Q, R, nx, ny)
    lower, upper = _as_domain(system.domain, nx)
    st = system.to_torch()
    dev = torch.device(device)

    t_setup = time.perf_counter()
    # ---- data (eq:dataset), seeded; regenerated identically on resume
    g = torch.Generator().manual_seed(int(seed))
    lo, hi = torch.as_tensor(lower), torch.as_tensor(upper)
    x_tr = lo + (hi - lo) * torch.rand(cfg["n_train"], nx, generator=g, dtype=torch.float64)
    x_va = lo + (hi - lo) * torch.rand(cfg["n_val"], nx, generator=g, dtype=torch.float64)
    _check_system_on(st, x_tr, "the training samples")
    _check_system_on(st, torch.as_tensor(_grid(lower, upper, _grid_size(nx, 21))),
                     "a grid of the domain")

    eqs = detectable_equilibria(system, Qn, Rn, equilibria)
    for e in eqs:
        if e.S is None:
            log.warning("%s: %s", getattr(system, "name", "system"), e.note)
    fit = [e for e in eqs if e.S is not None]
    ref = _reference(eqs if cfg["ref_are"] else [], st, x_tr, Qn, Rn)

    torch.manual_seed(int(seed))
    anchor = fit[0].x if (cfg["anchor"] and fit) else None
    model = InfoInvNet(nx, (lower, upper), hidden=cfg["hidden"], ref=ref, anchor=anchor)
    model.reset_parameters(torch.Generator().manual_seed(int(seed) + 1))
    net_cfg = model.config()
    meta = _meta(system, Qn, Rn, cfg, seed, net_cfg)
    model = model.to(device=dev, dtype=tdt)
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])

    n_it = math.ceil(cfg["n_train"] / cfg["batch"])
    total_it = cfg["epochs"] * n_it
    grow_it = int(cfg["grow"] * total_it)
    grow_c = (torch.as_tensor(fit[0].x, dtype=tdt, device=dev)
              if (fit and grow_it > 0) else None)
    state = {"epoch": 0, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0,
             "seconds": 0.0, "history": [], "completed": False, "adam_done": False,
             "polish_evals": 0, "polish_done": False, "polish_history": [], "lm_mu": None}
    lbfgs_state = None
    best_sd = copy.deepcopy(model.state_dict())

    ckpt = Path(out) / CHECKPOINT_NAME if out is not None else None
    if ckpt is not None and ckpt.exists() and resume:
        expect = {k: meta[k] for k in ("fingerprint", "system", "nx", "Q", "R", "architecture",
                                       "preset", "seed")}
        _, saved = load_checkpoint(ckpt, KIND, expect=expect)
        try:
            state.update(saved["train"]["state"])
            if state["adam_done"]:
                model.double()  # the polish runs in float64 (see _polish)
            model.load_state_dict(saved["train"]["model_current"])
            model.restore_buffers()
            opt.load_state_dict(saved["train"]["optimizer"])
            lbfgs_state = saved["train"].get("lbfgs")
            best_sd = saved["model"]
        except (KeyError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{ckpt} cannot be resumed: {exc}") from exc
        log.info("resumed stage 1 from %s at epoch %d", ckpt, state["epoch"])

    qn = float(np.sum(Qn ** 2)) or 1.0
    sup_x = sup_P = sup_n2 = tg = keep = None

    def to_dtype(dt):
        # (re)bind every tensor the losses use to dtype dt, from the float64 sources
        nonlocal Qt, Rt, xe_t, Se_t, Se_n, x_tr_d, x_va_d, sup_x, sup_P, sup_n2
        Qt = torch.as_tensor(Qn, dtype=dt, device=dev)
        Rt = torch.as_tensor(Rn, dtype=dt, device=dev)
        xe_t = torch.as_tensor(np.stack([e.x for e in fit]) if fit else np.zeros((0, nx)),
                               dtype=dt, device=dev)
        Se_t = torch.as_tensor(np.stack([e.S for e in fit]) if fit else np.zeros((0, nx, nx)),
                               dtype=dt, device=dev)
        Se_n = Se_t.square().sum((-1, -2)) if fit else None
        x_tr_d, x_va_d = x_tr.to(dev, dt), x_va.to(dev, dt)
        if tg is not None and bool(keep.any()):
            sup_x = tg["x"][keep].to(dev, dt)
            sup_P = tg["Pi"][keep].to(dev, dt)
            sup_n2 = sup_P.square().sum((-1, -2))

    Qt = Rt = xe_t = Se_t = Se_n = x_tr_d = x_va_d = None
    # ---- supervision from Riccati integration along characteristics (riccati_targets)
    sup_info = {"n": 0, "valid": 0, "from_eq": 0}
    if cfg["sup_weight"] > 0:
        gs = torch.Generator().manual_seed(int(seed) + 31337)
        xs0 = lo + (hi - lo) * torch.rand(cfg["sup_n"], nx, generator=gs, dtype=torch.float64)
        tg = riccati_targets(st, xs0, Qn, Rn, domain=(lower, upper),
                             equilibria=[(e.x, e.S) for e in fit], pi0=ref, T=cfg["sup_T"],
                             dt=cfg["sup_dt"], tol=cfg["sup_tol"])
        keep = tg["valid"]
        sup_info = {"n": cfg["sup_n"], "valid": int(keep.sum()),
                    "from_eq": int((keep & tg["from_eq"]).sum())}
        log.info("stage 1: %d of %d Riccati targets valid (%d from an equilibrium)",
                 int(keep.sum()), cfg["sup_n"], int(tg["from_eq"].sum()))
    to_dtype(tdt)
    if sup_x is not None:
        sup_bs = max(1, math.ceil(sup_x.shape[0] / n_it))
    setup_seconds = time.perf_counter() - t_setup

    def res_loss(xb):
        r, Pi = pdre_residual(model, st, xb, Qt, Rt, return_value=True)
        r2 = r.square().sum((-1, -2))
        if cfg["res_norm"] > 0:
            # per-sample relative residual: divide by the size of the terms of ϱ (detached)
            with torch.no_grad():
                A_, C_ = st.A(xb), st.C(xb)
                PiAt = Pi @ A_.transpose(-1, -2)
                PiGPi = Pi @ C_.transpose(-1, -2) @ torch.linalg.solve(Rt, C_) @ Pi
                LfPi = PiAt + PiAt.transpose(-1, -2) - PiGPi + Qt - r
                fro = torch.linalg.matrix_norm
                scale = (1.0 + (2 * fro(PiAt) + fro(PiGPi) + fro(LfPi)) / math.sqrt(qn)) ** 2
            return (r2 / scale ** cfg["res_norm"]).mean() / qn
        return r2.mean() / qn

    def eq_loss():
        d = (model(xe_t) - Se_t).square().sum((-1, -2)) / Se_n
        return cfg["eq_weight"] * d.sum()

    def loss_fn(xb, it_in_ep, sperm):
        loss = res_loss(xb)
        if fit and cfg["eq_weight"] > 0:
            loss = loss + eq_loss()
        if sup_x is not None:
            idx = sperm[(it_in_ep * sup_bs) % sup_x.shape[0]:][:sup_bs]
            d = (model(sup_x[idx]) - sup_P[idx]).square().sum((-1, -2)) / sup_n2[idx]
            loss = loss + cfg["sup_weight"] * d.mean()
        return loss

    def polish_loss(x_po, terms):
        # eq:optimization_P as stated (plain mean ‖ϱ‖², no per-sample weight) on a fixed
        # sample, + the ARE term, + polish_sup × the supervised term on all Riccati targets
        r = pdre_residual(model, st, x_po, Qt, None, terms=terms)
        loss = r.square().sum((-1, -2)).mean() / qn
        if fit and cfg["eq_weight"] > 0:
            loss = loss + eq_loss()
        if sup_x is not None and cfg["polish_sup"] > 0:
            d = (model(sup_x) - sup_P).square().sum((-1, -2)) / sup_n2
            loss = loss + cfg["polish_sup"] * d.mean()
        return loss

    # Levenberg–Marquardt rows: the loss of polish_loss as a sum of squares — upper triangles
    # (off-diagonal entries × √2, so that ‖·‖² is the Frobenius norm²) of ϱ(x) on a random
    # subset of the polish sample, of P̂⁻¹ − Π on a subset of the Riccati targets, and of
    # P̂⁻¹(x_e) − S_e; the subsets of step k are drawn from (seed, k), so a resume is exact.
    # J Jᵀ is formed from the layer factors of the MLP (kkl_casadi.info_gram)
    iu = torch.triu_indices(nx, nx)
    iu_w = torch.where(iu[0] == iu[1], 1.0, math.sqrt(2.0)).to(torch.float64)

    def res_row(P, LfP, Ax, G):
        return pdre_rho(P, LfP, Ax, G, Qt)[iu[0], iu[1]] * iu_w

    def value_row(P, _, target, norm):
        return (P - target)[iu[0], iu[1]] * iu_w / norm

    def lm_rows(k, x_po, terms):
        from .gram import FactoredBlock, FactoredRows
        gk = torch.Generator().manual_seed(int(seed) * 1_000_033 + int(k))
        ir = torch.randperm(x_po.shape[0], generator=gk)[:cfg["lm_rows"]].to(dev)
        fx, Ax, G = (t[ir] for t in terms)
        blocks = [FactoredBlock(res_row, x_po[ir], fx, (Ax, G),
                                1.0 / math.sqrt(ir.numel() * qn))]
        if sup_x is not None and cfg["polish_sup"] > 0:
            js = torch.randperm(sup_x.shape[0], generator=gk)[:cfg["lm_sup_rows"]].to(dev)
            blocks.append(FactoredBlock(value_row, sup_x[js], None, (sup_P[js], sup_n2[js].sqrt()),
                                        math.sqrt(cfg["polish_sup"] / js.numel())))
        if fit and cfg["eq_weight"] > 0:
            blocks.append(FactoredBlock(value_row, xe_t, None, (Se_t, Se_n.sqrt()),
                                        math.sqrt(cfg["eq_weight"])))
        return FactoredRows(model, blocks)

    def val_loss():
        with torch.no_grad():
            r2 = _batched(lambda xb: pdre_residual(model, st, xb, Qt, Rt)
                          .square().sum((-1, -2)), x_va_d)
            v = float(r2.mean()) / qn
            if fit and cfg["eq_weight"] > 0:
                v += float(eq_loss())
        return v

    def save(completed: bool, lbfgs=None):
        if ckpt is None:
            return
        state["completed"] = completed
        train = {"model_current": model.state_dict(), "optimizer": opt.state_dict(),
                 "state": dict(state)}
        if lbfgs is not None:
            train["lbfgs"] = lbfgs.state_dict()
        save_checkpoint(ckpt, KIND, meta, {"model": best_sd, "train": train})

    run_epochs = cfg["epochs"] - state["epoch"]
    if stop_after is not None:
        run_epochs = min(run_epochs, int(stop_after))
    stop_early = bool(state["completed"] or state["adam_done"])
    bar = tqdm(total=cfg["epochs"], initial=state["epoch"], disable=not progress,
               desc=f"stage1 {getattr(system, 'name', '')}", unit="ep")
    if not state["completed"]:  # reloading a finished run costs it no training time
        state["seconds"] += setup_seconds
    t_start = time.perf_counter()
    ep_done = 0
    while not stop_early and ep_done < run_epochs:
        ep = state["epoch"]
        model.train()
        perm = torch.randperm(cfg["n_train"],
                              generator=torch.Generator().manual_seed(int(seed) * 100003 + ep))
        sperm = None if sup_x is None else torch.randperm(
            sup_x.shape[0], generator=torch.Generator().manual_seed(int(seed) * 7919 + ep))
        tot = 0.0
        for i in range(n_it):
            it = ep * n_it + i
            lr = cfg["lr_min"] + 0.5 * (cfg["lr"] - cfg["lr_min"]) * (
                1 + math.cos(math.pi * it / max(1, total_it)))
            for pg in opt.param_groups:
                pg["lr"] = lr
            xb = x_tr_d[perm[i * cfg["batch"]:(i + 1) * cfg["batch"]].to(dev)]
            if grow_c is not None and it < grow_it:
                # curriculum: the sampled box grows from 10 % to 100 % about the equilibrium
                # (characteristics leave the equilibrium, so the solution is built outward)
                alpha = 0.1 + 0.9 * it / grow_it
                xb = grow_c + alpha * (xb - grow_c)
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(xb, i, sperm)
            if not torch.isfinite(loss):
                raise DataError(f"stage-1 loss became {loss.item()} at epoch {ep}: the residual "
                                "overflowed (f or the weights too large for this domain?)")
            loss.backward()
            opt.step()
            tot += float(loss.detach())
        v = val_loss()
        state["history"].append([ep, tot / n_it, v])
        state["epoch"] = ep + 1
        if v < state["best_val"]:
            state.update(best_val=v, best_epoch=ep, bad_epochs=0)
            best_sd = copy.deepcopy(model.state_dict())
        else:
            state["bad_epochs"] += 1
        ep_done += 1
        bar.update(1)
        bar.set_postfix(train=f"{tot / n_it:.3g}", val=f"{v:.3g}", lr=f"{lr:.2g}")
        log.debug("epoch %d train %.4g val %.4g", ep, tot / n_it, v)
        if state["bad_epochs"] >= cfg["patience"]:
            log.info("early stop at epoch %d (best %d)", ep, state["best_epoch"])
            stop_early = True
        state["seconds"] += time.perf_counter() - t_start
        t_start = time.perf_counter()
        if ckpt is not None and (state["epoch"] % cfg["ckpt_every"] == 0):
            save(False)
    bar.close()
    state["adam_done"] = bool(stop_early or state["epoch"] >= cfg["epochs"])
    lbfgs = None
    if state["adam_done"] and cfg["polish_iters"] > 0 and not state["polish_done"]:
        units = None if stop_after is None else int(stop_after) - ep_done
        model.double().restore_buffers()  # the polish runs in float64, whatever the Adam dtype
        to_dtype(torch.float64)
        x_po = x_tr_d[:cfg["polish_n"]]
        terms = pdre_terms(st, x_po, Rt)  # fixed sample: f, A, CᵀR⁻¹C once
        if state["polish_evals"] == 0:
            model.load_state_dict(best_sd)  # start from the best Adam weights
            model.restore_buffers()
            state["lm_mu"] = cfg["lm_mu"]
        if cfg["polish_method"] == "lm":
            run = _lm_chunks(model, state, lambda k: lm_rows(k, x_po, terms), cfg["lm_gram"])
        else:
            run, lbfgs = _lbfgs_chunks(model, cfg, lbfgs_state,
                                       lambda: polish_loss(x_po, terms))
        best_sd = _polish(model, best_sd, state, cfg, units, run=run,
                          save=lambda: save(False, lbfgs), val_loss=val_loss,
                          progress=progress, name=getattr(system, "name", ""))
    completed = state["adam_done"] and (cfg["polish_iters"] <= 0 or state["polish_done"])
    save(completed, None if completed else lbfgs)

    final = InfoInvNet(**net_cfg)
    final.load_state_dict({k: v.to(torch.float64).cpu() for k, v in best_sd.items()})
    final.restore_buffers()
    final.eval()
    final.meta = meta
    metrics = stage1_metrics(final, system, Qn, Rn, x_val=x_va, grid=cfg["grid"],
                             seed=seed, equilibria=equilibria)
    metrics.update({"train_seconds": float(state["seconds"]), "epochs_run": state["epoch"],
                    "best_epoch": state["best_epoch"], "best_val_loss": state["best_val"],
                    "completed": bool(completed), "preset": cfg["name"], "seed": int(seed),
                    "dtype": cfg["dtype"], "Q": Qn.tolist(), "R": Rn.tolist(),
                    "system": meta["system"], "n_train": cfg["n_train"],
                    "riccati_targets": sup_info, "polish_evals": int(state["polish_evals"])})
    if out is not None:
        atomic_write_json(Path(out) / METRICS_NAME, metrics)
    return final, metrics
