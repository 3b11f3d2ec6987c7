"""Stage 2 training: :func:`train_observer` on ``ℓ_pde + ℓ_inv + ℓ_opt`` (eq:loss_L).

The steps, each a function of this module: :func:`_resolve_cfg` (the options, checked),
:func:`_check_provenance` (the frozen ``P̂⁻¹`` was trained for this system, Q, R),
:class:`_Run` (data, model, optimizer, checkpoint: resumable), :func:`_adam_step` (one
mini-batch of eq:loss_L), :func:`_polish_phase` (Levenberg–Marquardt steps on the same loss
after Adam, :mod:`.polish`), :func:`evaluate_losses` (the ``stage2`` metrics on validation
points); :func:`train_observer` strings them together and returns a :class:`Stage2Result`.
With the option ``restarts`` > 1, :func:`_best_restart` trains from several seeds
(:func:`restart_seed`) and keeps the best on validation trajectories (:func:`trajectory_score`)
or by the training objective on validation points (:func:`selection_loss`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import logging
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from .. import storage as _io
from ..device import resolve_device
from ..errors import CheckpointError, ConfigError, DataError
from ..systems.frozen import joint_domain
from ..sampling import replace_by_trajectories
from ..sampling import uniform_points as _uniform
from ..seeding import check_seed, generator
from ..weights import check_weights, same_weight, weight_matrix
from .checkpoint import CKPT_KIND, _meta_for
from .losses import bind_input, kkl_losses, sample_ball
from .model import KKLModel, KKLObserver, _Cast, build_model
from .presets import PRESETS, VARIANTS, _dtype, _poles_arg

log = logging.getLogger(__name__)
Tensor = torch.Tensor
_RESTART = 104_729     # offset of the restart seeds' generator (restart_seed)
_VALIDATION = 130_363  # offset of the validation trajectories' seed (validation_seed)


def _resolve_cfg(preset: str, config: Mapping[str, Any] | None) -> dict:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = copy.deepcopy(PRESETS[preset])
    for k, v in (config or {}).items():
        if k not in cfg:
            raise ConfigError(f"unknown stage-2 option {k!r}; known: {sorted(cfg)}")
        cfg[k] = v
    for k in ("n_train", "n_val", "iters", "batch", "hidden", "layers", "nq", "lm_points",
              "lm_chunk", "lm_steps", "restarts", "restart_traj"):
        low = 0 if k == "lm_steps" else 1
        if isinstance(cfg[k], bool) or not isinstance(cfg[k], (int, np.integer)) or cfg[k] < low:
            raise ConfigError(f"{k} must be an integer >= {low}, got {cfg[k]!r}")
    for k in ("lr", "radius", "rate", "eps", "lm_mu"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] > 0):
            raise ConfigError(f"{k} must be a positive number, got {cfg[k]!r}")
    for k in ("w_pde", "w_inv", "w_opt", "w_gain", "w_pde_state", "warmup", "traj_fraction",
              "traj_speed"):
        if not (isinstance(cfg[k], (int, float)) and math.isfinite(cfg[k]) and cfg[k] >= 0):
            raise ConfigError(f"{k} must be a non-negative number, got {cfg[k]!r}")
    for k in ("traj_fraction", "traj_speed"):
        if cfg[k] > 1:
            raise ConfigError(f"{k} is a fraction of the samples in [0, 1], got {cfg[k]!r}")
    if not (isinstance(cfg["traj_horizon"], (int, float)) and math.isfinite(cfg["traj_horizon"])
            and cfg["traj_horizon"] > 0):
        raise ConfigError(f"traj_horizon must be a positive number of seconds, got "
                          f"{cfg['traj_horizon']!r}")
    if cfg["restart_select"] not in _RESTART_SELECT:
        raise ConfigError(f"restart_select must be one of {sorted(_RESTART_SELECT)}, got "
                          f"{cfg['restart_select']!r}")
    if not isinstance(cfg["poles"], str):
        p = np.asarray(cfg["poles"], dtype=complex).ravel()
        cfg["poles"] = [[float(a.real), float(a.imag)] for a in p]
    return cfg


#: options introduced after checkpoints were first written, with the value that reproduces
#: the behaviour before them (a checkpoint without the key resumes under that value)
_ADDED_OPTIONS = {"traj_fraction": 0.0, "traj_horizon": 30.0, "traj_speed": 0.0,
                  "restarts": 1, "restart_select": "trajectories", "restart_traj": 50,
                  "w_pde_state": 0.0}
#: how :func:`_best_restart` scores a restart
_RESTART_SELECT = ("trajectories", "loss")
#: the options of the choice among restarts, left out of each restart's own training
_RESTART_KEYS = ("restarts", "restart_select", "restart_traj")


def _state_hash(mod: nn.Module) -> str:
    hsh = hashlib.sha256()
    for k, v in sorted(mod.state_dict().items()):
        hsh.update(k.encode())
        hsh.update(v.detach().cpu().to(torch.float64).numpy().tobytes())
    return hsh.hexdigest()[:16]


def _draw_samples(system, cfg, gen: torch.Generator, dt) -> tuple[Tensor, Tensor]:
    """Training and validation points: uniform in the (joint) domain, with the fraction
    ``traj_fraction`` of each set replaced by states along the plant's trajectories
    (:func:`kkl_casadi.sampling.trajectory_points`)."""
    box = joint_domain(system)
    x_train = _uniform(cfg["n_train"], box, gen, torch.float64)
    x_val = _uniform(cfg["n_val"], box, gen, torch.float64)
    frac = float(cfg["traj_fraction"])
    if frac > 0:
        if getattr(system, "nu", 0):
            raise ConfigError("traj_fraction > 0 needs an autonomous system (the trajectories "
                              "of a system with inputs depend on the signal); set it to 0")
        for xs in (x_train, x_val):
            replace_by_trajectories(system, xs, frac, cfg["traj_horizon"], gen,
                                    speed_share=cfg["traj_speed"])
    return x_train.to(dt), x_val.to(dt)


class _Ctx:
    """Everything the loss needs, bound once."""

    def __init__(self, model: KKLModel, tsys, info_inv, R_inv: Tensor, l_opt, *,
                 w_gain: float = 1.0, radius: float = 0.1, pde_state: bool = False):
        self.model, self.tsys, self.info, self.R_inv, self.l_opt = model, tsys, info_inv, \
            R_inv, l_opt
        self.w_gain, self.radius, self.pde_state = float(w_gain), float(radius), bool(pde_state)

    def losses(self, x: Tensor, e: Tensor, *, l_opt, diagnostics: bool = False):
        """eq:loss_L on the samples ``x`` (states, or joint points ``(x, u)`` with inputs)."""
        m = self.model
        mats = m.phi.matrices()
        apply, apply_jac, apply_jac_y = m.phi.apply, m.phi.apply_jac, m.phi.apply_jac_y
        # φ̂ is differentiated once in the parameters here (∂φ̂/∂z in closed form), so the
        # neuron loop runs without autograd (implicit-function gradient, see ren_apply)
        b = bind_input(x, m.tau.n_out, self.tsys, self.info,
                       lambda z, y: apply(mats, z, y, implicit_grad=True),
                       lambda z, y: apply_jac(mats, z, y, implicit_grad=True),
                       lambda z, y: apply_jac_y(mats, z, y, implicit_grad=True),
                       latent_input=m.latent_input)
        return kkl_losses(m.T, m.tau, b.phi, b.f, b.h, b.A, b.C, b.info_inv, self.R_inv, b.x,
                          e, l_opt=l_opt, with_diagnostics=diagnostics, w_gain=self.w_gain,
                          y_radius=self.radius, phi_jac=b.phi_jac, phi_jac_y=b.phi_jac_y,
                          pde_state=self.pde_state)


def evaluate_losses(observer: KKLObserver, info_inv: nn.Module, R, x: Tensor, *,
                    radius: float = 0.1, seed: int = 0, chunk: int = 2048) -> dict[str, float]:
    """Validation metrics (the ``stage2`` block of metrics.json) of an observer on the points ``x``.

    Returns ``l_pde``, ``l_inv``, ``l_pde_state`` (ℓ_pde in the state's units,
    :func:`~.losses.kkl_losses`), ``l_opt`` (the variant's own form, or the paper's for the
    variants trained without ℓ_opt), ``l_opt_paper``, ``l_opt_latent``, ``l_opt_rel`` =
    mean |(Ψ̂_opt − Ψ̂_KKL)(x − x̂)|² / mean |Ψ̂_opt (x − x̂)|², ``l_gain`` (the gain term of
    the latent ℓ_opt, unweighted), ``gain_rel`` = mean ‖∂τ̂/∂z ∂φ̂/∂y − P̂⁻¹CᵀR⁻¹‖_F² /
    mean ‖P̂⁻¹CᵀR⁻¹‖_F² (the measurement-gain mismatch) and ``contraction_rate``.
    """
    sysm = observer.system
    if sysm is None:
        raise ConfigError("evaluate_losses needs observer.system")
    tsys = sysm.to_torch()
    d = observer.dtype
    R_inv = torch.as_tensor(np.linalg.inv(weight_matrix(R, sysm.ny, "R", definite=True)), dtype=d)
    w_gain = float(observer.meta.get("config", {}).get("w_gain", 0.0))  # older: no gain term
    ctx = _Ctx(observer.model, tsys, _Cast(info_inv), R_inv, None, w_gain=w_gain,
               radius=radius)
    gen = generator(seed, offset=7919)
    e_all = sample_ball(x.shape[0], observer.nz, radius, gen).to(device=x.device, dtype=d)
    sums: dict[str, float] = {}
    n = 0
    for i in range(0, x.shape[0], chunk):
        xb = x[i:i + chunk].to(d)
        with torch.enable_grad():  # torch.func needs autograd on; nothing is kept
            out = ctx.losses(xb, e_all[i:i + chunk], l_opt=None, diagnostics=True)
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) * xb.shape[0]
        n += xb.shape[0]
    res = {k: v / n for k, v in sums.items()}
    variant_lopt = observer.meta.get("l_opt") or "paper"
    metrics = {
        "l_pde": res["l_pde"], "l_inv": res["l_inv"], "l_pde_state": res["l_pde_state"],
        "l_opt": res["l_opt_latent"] if variant_lopt == "latent" else res["l_opt_paper"],
        "l_opt_rel": res["opt_num"] / res["opt_den"] if res["opt_den"] > 0 else float("nan"),
        "l_opt_paper": res["l_opt_paper"], "l_opt_latent": res["l_opt_latent"],
        "l_gain": res["l_gain"],
        "gain_rel": res["gain_num"] / res["gain_den"] if res["gain_den"] > 0 else float("nan"),
        "contraction_rate": float(observer.certificate()[1]),
    }
    return metrics


class Stage2Result(NamedTuple):
    """What :func:`train_observer` returns (unpacks as ``observer, metrics``).

    Attributes
    ----------
    observer : KKLObserver
        The trained observer (eval mode, on the training device).
    metrics : dict
        The ``stage2`` block of metrics.json on the validation points
        (:func:`evaluate_losses`: ``l_pde``, ``l_inv``, ``l_opt``, ``l_opt_rel``,
        ``contraction_rate``, …) plus ``train_seconds``, ``variant``, ``name``, ``iters``,
        ``preset``.
    """

    observer: KKLObserver
    metrics: dict


def _check_provenance(info_inv: nn.Module, system, Qm: np.ndarray, Rm: np.ndarray) -> None:
    """Refuse a ``P̂⁻¹`` whose checkpoint metadata (``info_inv.meta``, set by
    :func:`~kkl_casadi.riccati.load_info_inv`) names another system, Q or R."""
    meta = getattr(info_inv, "meta", None)
    if not isinstance(meta, Mapping):
        return  # a user's own module (e.g. ConstantInfoInv): nothing recorded to check
    fp = meta.get("fingerprint")
    if fp and fp != system.fingerprint:
        raise CheckpointError(
            f"the P̂⁻¹ was trained for system {meta.get('system')!r} (fingerprint {fp}), not "
            f"for {system.name!r} ({system.fingerprint}); train stage 1 for this system")
    for key, want in (("Q", Qm), ("R", Rm)):
        got = meta.get(key)
        if got is not None and not same_weight(got, want):
            raise CheckpointError(
                f"the P̂⁻¹ was trained with {key} = {np.asarray(got).tolist()}, not "
                f"{want.tolist()}; train stage 1 with the same {key} (--{key} on the CLI)")


class _Run:
    """One training: data, model, optimizer, history and the resumable checkpoint."""

    def __init__(self, system, info, Qm, Rm, variant, preset, seed, cfg, out, dev):
        spec = VARIANTS[variant]
        self.cfg, self.variant, self.seed, self.dev, self.Rm = cfg, variant, seed, dev, Rm
        dt = _dtype(cfg["dtype"])
        self.meta = _meta_for(system, Qm, Rm, variant, preset, seed, cfg, _state_hash(info))
        # data (float64 draw, then cast: same points whatever the dtype)
        # samples of the domain, or with known inputs of domain × input_domain: joint points
        self.x_train, self.x_val = (v.to(dev) for v in _draw_samples(system, cfg,
                                                                     generator(seed), dt))
        if not torch.isfinite(self.x_train).all():
            raise DataError("non-finite training points; check the domain")
        cfg_b = dict(cfg, poles=_poles_arg(cfg["poles"]))
        self.model = build_model(system.nx, system.ny, system.domain, cfg_b, spec["latent"],
                                 generator(seed, offset=1),
                                 x_ref=self.x_train[:, :system.nx].cpu(),
                                 input_domain=getattr(system, "input_domain", None)
                                 if getattr(system, "nu", 0) else None).to(dev)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.Adam(self.params, lr=cfg["lr"])
        self.start, self.elapsed, self.history = 0, 0.0, []
        self.lm_state: dict = {}
        self.ckpt = self.json_path = None
        if out is not None:
            self.ckpt = Path(out) / f"observer_{variant}.pt"
            self.json_path = Path(out) / f"stage2_{variant}.json"
        self.observer = KKLObserver(self.model, spec["name"], system=system, meta=self.meta)
        R_inv = torch.as_tensor(np.linalg.inv(Rm), dtype=dt, device=dev)
        self.ctx = _Ctx(self.model, system.to_torch(), _Cast(info), R_inv, spec["l_opt"],
                        w_gain=cfg["w_gain"], radius=cfg["radius"],
                        pde_state=cfg["w_pde_state"] > 0)

    def resume(self) -> None:
        """Continue from (or return) a checkpoint with the same metadata."""
        if self.ckpt is None or not self.ckpt.is_file():
            return
        expect = {k: self.meta[k] for k in ("fingerprint", "Q", "R", "variant", "preset",
                                            "seed", "info_inv_hash")}
        m_old, st = _io.load_checkpoint(self.ckpt, CKPT_KIND, expect=expect,
                                        map_location=self.dev)
        # an option added after the checkpoint was written had its default's effect there
        old_cfg = dict(_ADDED_OPTIONS, **m_old.get("config", {}))
        new_cfg = json.loads(json.dumps(self.cfg))  # as recorded (lists, not tuples)
        if new_cfg != old_cfg:
            diff = sorted(k for k in set(old_cfg) | set(new_cfg)
                          if old_cfg.get(k) != new_cfg.get(k))
            raise CheckpointError(
                f"{self.ckpt} was trained with other stage-2 options ({', '.join(diff)}); use "
                "another --out directory or retrain")
        self.model.load_state_dict(st["model"])
        self.start, self.elapsed = int(st["iteration"]), float(st["train_seconds"])
        self.history = list(m_old.get("history", []))
        if st.get("optimizer"):
            self.opt.load_state_dict(st["optimizer"])
        self.lm_state = dict(st.get("lm") or {})
        if "restart" in m_old:
            self.meta["restart"] = m_old["restart"]
        log.info("stage 2 %s: resuming from %s at iteration %d", self.variant, self.ckpt,
                 self.start)

    def save(self, it: int, final: bool, secs: float) -> None:
        if self.ckpt is None:
            return
        m = dict(self.meta, history=self.history, done=final)
        state = {"model": self.model.state_dict(), "iteration": it, "train_seconds": secs,
                 "optimizer": self.opt.state_dict(), "lm": dict(self.lm_state)}
        _io.save_checkpoint(self.ckpt, CKPT_KIND, m, state)


def _lr_at(cfg, it: int) -> float:
    """Linear warm-up over ``warmup`` of the iterations, then cosine decay to
    ``lr · lr_min_ratio``."""
    iters = cfg["iters"]
    lr = cfg["lr"] * (cfg["lr_min_ratio"] + (1 - cfg["lr_min_ratio"])
                      * 0.5 * (1 + math.cos(math.pi * it / iters)))
    n_warm = int(cfg["warmup"] * iters)
    if it < n_warm:
        lr *= (it + 1) / n_warm
    return lr


def _adam_step(run: _Run, it: int, l_opt) -> Tensor:
    """One Adam step on a mini-batch of eq:loss_L; the batch and the ball samples of
    iteration ``it`` depend on (seed, it) only, so a resumed run reproduces an uninterrupted
    one."""
    cfg, dev = run.cfg, run.dev
    g = generator(run.seed, mult=1_000_003, offset=it)
    idx = torch.randint(0, run.x_train.shape[0], (cfg["batch"],), generator=g)
    xb = run.x_train[idx.to(dev)]
    e = sample_ball(cfg["batch"], run.observer.nz, cfg["radius"], g).to(
        device=dev, dtype=xb.dtype)
    lr = _lr_at(cfg, it)
    for grp in run.opt.param_groups:
        grp["lr"] = lr
    ls = run.ctx.losses(xb, e, l_opt=l_opt if cfg["w_opt"] > 0 else None)
    loss = cfg["w_pde"] * ls["l_pde"] + cfg["w_inv"] * ls["l_inv"]
    if "l_opt" in ls:
        loss = loss + cfg["w_opt"] * ls["l_opt"]
    if cfg["w_pde_state"] > 0:
        loss = loss + cfg["w_pde_state"] * ls["l_pde_state"]
    if not torch.isfinite(loss):
        raise DataError(f"stage 2 {run.variant}: non-finite loss at iteration {it}; lower lr "
                        "(config={'lr': ...}) or check P̂⁻¹ / the system on the domain")
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if cfg["grad_clip"]:
        torch.nn.utils.clip_grad_norm_(run.params, cfg["grad_clip"])
    run.opt.step()
    return loss.detach()


def _polish_phase(run: _Run, l_opt, bar, t0: float) -> None:
    """Levenberg–Marquardt steps after Adam (:mod:`.polish`), checkpointed every
    ``lm_chunk`` steps; the checkpoint's iteration counts Adam iterations, then LM steps."""
    from .polish import lm_polish
    cfg = run.cfg
    iters, steps = cfg["iters"], cfg["lm_steps"]
    k = max(run.start - iters, 0)
    info = run.ctx.info.mod
    log.info("stage 2 %s: Levenberg–Marquardt polish, %d steps on %d points each",
             run.variant, steps - k, cfg["lm_points"])
    while k < steps:
        nxt = min(k + cfg["lm_chunk"], steps)
        run.lm_state = lm_polish(run.model, run.ctx.tsys, info, run.ctx.R_inv,
                                 l_opt if cfg["w_opt"] > 0 else None, cfg,
                                 run.x_train, seed=run.seed, start=k, steps=nxt,
                                 state=run.lm_state, bar=bar)
        k = nxt
        run.save(iters + k, False, run.elapsed + time.perf_counter() - t0)
    log.info("stage 2 %s: %d of %d LM steps accepted, last step's loss %.3e", run.variant,
             run.lm_state.get("accepted", 0), steps, run.lm_state.get("loss", math.nan))


def train_observer(system, info_inv: nn.Module, Q, R, *, variant: str, preset: str = "quick",
                   seed: int = 0, out=None, device: str = "cpu", progress: bool = True,
                   resume: bool = True, config: Mapping[str, Any] | None = None
                   ) -> Stage2Result:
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
    variant : {"opt", "opt_latent", "contract", "heuristic"}
        See :data:`~.presets.VARIANTS`.
    preset : {"smoke", "quick", "paper"}
        See :data:`~.presets.PRESETS`.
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
    config : mapping, optional
        Overrides of the preset entries (e.g. ``{"nz": 4, "rate": 0.05, "iters": 500}``),
        applied after the plant's ``system.stage2_options``.

    Returns
    -------
    Stage2Result
        ``(observer, metrics)``; see :class:`Stage2Result`.

    Raises
    ------
    ConfigError, DataError, CheckpointError
    """
    if variant not in VARIANTS:
        raise ConfigError(f"unknown variant {variant!r}; choose from {sorted(VARIANTS)}")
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
    cfg = _resolve_cfg(preset, dict(getattr(system, "stage2_options", None) or {},
                                    **(config or {})))
    seed = check_seed(seed)
    Qm, Rm = check_weights(Q, R, system.nx, system.ny)
    _check_provenance(info_inv, system, Qm, Rm)
    dev = resolve_device(device)
    info = copy.deepcopy(info_inv).to(dev)
    for p in info.parameters():
        p.requires_grad_(False)
    info.eval()
    run = _Run(system, info, Qm, Rm, variant, preset, seed, cfg, out, dev)
    if resume:
        run.resume()
    if cfg["restarts"] > 1 and run.start < cfg["iters"] + cfg["lm_steps"]:
        _best_restart(run, system, info, Qm, Rm, preset, out, dev, progress, resume)
    else:
        _train(run, progress)
    return _finish(run, info, preset)


def _train(run: _Run, progress: bool) -> None:
    """Adam iterations, then the LM polish, from ``run.start`` on (in place on ``run``)."""
    cfg, variant, info = run.cfg, run.variant, run.ctx.info.mod
    iters, l_opt = cfg["iters"], VARIANTS[variant]["l_opt"]
    total = iters + cfg["lm_steps"]
    bar = None
    if progress and run.start < total:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, initial=run.start, desc=f"stage 2 {variant}", leave=False,
                   dynamic_ncols=True)
    run.model.train()
    t0 = time.perf_counter()
    for it in range(run.start, iters):
        loss = _adam_step(run, it, l_opt)
        done = it + 1
        if bar is not None:
            bar.update(1)
            if done % 10 == 0 or done == iters:  # reading the loss syncs a GPU: not every step
                bar.set_postfix(loss=f"{float(loss):.3e}")
        if done % cfg["val_every"] == 0 or done == iters:
            vm = evaluate_losses(run.observer, info, run.Rm, run.x_val, radius=cfg["radius"],
                                 seed=run.seed)
            run.history.append({"iteration": done, **{k: vm[k] for k in
                                                      ("l_pde", "l_inv", "l_opt", "l_opt_rel")}})
            log.info("stage 2 %s it %d: %s", variant, done, run.history[-1])
        if done % cfg["ckpt_every"] == 0 or done == iters:
            run.save(done, False, run.elapsed + time.perf_counter() - t0)
    if run.start < total and cfg["lm_steps"] > 0:
        _polish_phase(run, l_opt, bar, t0)
    if bar is not None:
        bar.close()
    if run.start < total:
        run.elapsed += time.perf_counter() - t0
        run.start = total


def _finish(run: _Run, info: nn.Module, preset: str) -> Stage2Result:
    """The validation metrics of a trained run, its final checkpoint and ``stage2_*.json``."""
    cfg, variant = run.cfg, run.variant
    total = cfg["iters"] + cfg["lm_steps"]
    run.model.eval()
    metrics = evaluate_losses(run.observer, info, run.Rm, run.x_val, radius=cfg["radius"],
                              seed=run.seed)
    if cfg["lm_steps"] and (not run.history or run.history[-1]["iteration"] != total):
        run.history.append({"iteration": total, **{k: metrics[k] for k in
                                                   ("l_pde", "l_inv", "l_opt", "l_opt_rel")}})
    metrics.update(train_seconds=run.elapsed, variant=variant, name=VARIANTS[variant]["name"],
                   iters=cfg["iters"], lm_steps=cfg["lm_steps"],
                   lm_accepted=int(run.lm_state.get("accepted", 0)), preset=preset)
    if "restart" in run.meta:
        metrics["restart"] = run.meta["restart"]
    if run.ckpt is not None:
        run.save(total, True, run.elapsed)
        _io.atomic_write_json(run.json_path, metrics)
    return Stage2Result(run.observer, metrics)


def restart_seed(seed: int, r: int) -> int:
    """Seed of restart ``r`` of a stage-2 training with ``seed``: ``seed`` itself for
    ``r = 0`` (one restart is the plain training), else a draw of ``(seed, r)`` that no small
    run seed repeats."""
    if r == 0:
        return int(seed)
    g = generator(seed, mult=4_000_037, offset=_RESTART + r)
    return int(torch.randint(0, 2 ** 62, (1,), generator=g))


def selection_loss(metrics: Mapping[str, float], cfg: Mapping[str, Any], variant: str) -> float:
    """The training objective ``w_pde ℓ_pde + w_inv ℓ_inv (+ w_opt ℓ_opt)`` (eq:loss_L) from
    validation metrics (:func:`evaluate_losses`); ℓ_opt counts only for the variants trained
    on it."""
    loss = cfg["w_pde"] * metrics["l_pde"] + cfg["w_inv"] * metrics["l_inv"]
    if VARIANTS[variant]["l_opt"] is not None and cfg["w_opt"] > 0:
        loss += cfg["w_opt"] * metrics["l_opt"]
    if cfg.get("w_pde_state", 0.0) > 0:
        loss += cfg["w_pde_state"] * metrics["l_pde_state"]
    return float(loss)


def validation_seed(seed: int) -> int:
    """Seed of the validation trajectories that choose among the restarts of a run with
    ``seed``: a draw of ``seed``, never a small run seed, so the test trajectories of a run
    (drawn with the run seed itself) take no part in the choice."""
    g = generator(seed, mult=6_000_011, offset=_VALIDATION)
    return int(torch.randint(0, 2 ** 62, (1,), generator=g))


def trajectory_score(observer: KKLObserver, system, seed: int, n_traj: int,
                     device=None) -> tuple[float, int]:
    """``(rmse, diverged)`` of ``observer`` in Test M (the evaluation protocol: measurement
    noise, RMSE over t ∈ [15, 30] s, diverged = trajectories with |x̂| > 100 or not finite) on
    ``n_traj`` validation trajectories drawn with :func:`validation_seed` ``(seed)``."""
    from ..evaluation.metrics import evaluate_observers
    block = evaluate_observers(system, {"k": observer}, test="M", n_traj=n_traj,
                               seed=validation_seed(seed), progress=False,
                               keep_trajectories=False, device=device).block
    return float(block["M"]["k"]["rmse"]), int(block["M"]["k"]["diverged"])


def _best_restart(run: _Run, system, info, Qm, Rm, preset, out, dev, progress, resume) -> None:
    """Train ``restarts`` observers from the seeds :func:`restart_seed` (each resumable, in
    ``out/restarts_<variant>/r<k>``, a plain training with its seed) and put the best into
    ``run``.

    ``restart_select = "trajectories"`` (default): the fewest diverged, then the lowest RMSE
    of :func:`trajectory_score` on ``restart_traj`` validation trajectories.  ``"loss"``: the
    lowest :func:`selection_loss` on the validation points of ``run`` (drawn from the run's
    seed; no restart trains on them: restart 0 draws them as its validation set, the others
    draw their own data), with the same ball perturbations of ℓ_opt for every restart.
    """
    cfg, variant = run.cfg, run.variant
    one = dict(cfg, **{k: _ADDED_OPTIONS[k] for k in _RESTART_KEYS})
    scores, diverged, seeds, secs = [], [], [], 0.0
    best = None
    for r in range(cfg["restarts"]):
        s_r = restart_seed(run.seed, r)
        log.info("stage 2 %s: restart %d of %d (seed %d)", variant, r + 1, cfg["restarts"], s_r)
        sub = _Run(system, info, Qm, Rm, variant, preset, s_r, one,
                   None if out is None else Path(out) / f"restarts_{variant}" / f"r{r}", dev)
        if resume:
            sub.resume()
        if sub.start < cfg["iters"] + cfg["lm_steps"]:  # a finished restart is only reloaded
            _train(sub, progress)
            if sub.ckpt is not None:
                _finish(sub, info, preset)
        sub.model.eval()
        if cfg["restart_select"] == "trajectories":
            sc, dv = trajectory_score(sub.observer, system, run.seed, cfg["restart_traj"],
                                      device=dev)
        else:
            m = evaluate_losses(sub.observer, info, Rm, run.x_val, radius=cfg["radius"],
                                seed=run.seed)
            sc, dv = selection_loss(m, cfg, variant), 0
        scores.append(sc)
        diverged.append(dv)
        seeds.append(s_r)
        secs += sub.elapsed
        if best is None or (dv, sc) < (diverged[best[0]], scores[best[0]]):  # first of ties
            best = (r, sub)
        log.info("stage 2 %s: restart %d %s score %.4e", variant, r + 1,
                 cfg["restart_select"], scores[-1])
    r, sub = best
    run.model.load_state_dict(sub.model.state_dict())
    run.history, run.lm_state = list(sub.history), dict(sub.lm_state)
    run.start, run.elapsed = cfg["iters"] + cfg["lm_steps"], secs
    run.meta["restart"] = {"chosen": r, "seeds": seeds, "select": cfg["restart_select"],
                           "score": scores}
    if cfg["restart_select"] == "trajectories":
        run.meta["restart"]["diverged"] = diverged
    log.info("stage 2 %s: kept restart %d of %d (%s score %.4e)", variant, r + 1,
             cfg["restarts"], cfg["restart_select"], scores[r])
