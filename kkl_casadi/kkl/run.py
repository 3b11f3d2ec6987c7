"""One stage-2 training, resumable: its data (:func:`draw_samples`), model, optimizer and
checkpoint (:class:`TrainingRun`), the Adam steps on eq:loss_L, the Levenberg–Marquardt
polish and the trajectory-consistency phase (:func:`train_run`), the final metrics and files
(:func:`finish_run`)."""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from .. import storage as _io
from ..errors import CheckpointError, ConfigError, DataError
from ..options import VARIANTS, torch_dtype
from ..options.stage2 import ADDED_OPTIONS, SHOOT_KEYS, poles_arg
from ..riccati.view import joint_domain
from ..sampling import replace_by_trajectories, uniform_points
from ..seeding import generator
from ..weights import same_weight
from .checkpoint import CKPT_KIND, _meta_for, observer_path, recorded_variant, stage2_json_path
from .losses import sample_ball
from .model import KKLObserver, Cast, build_model
from .objective import LossContext, evaluate_losses

log = logging.getLogger(__name__)
Tensor = torch.Tensor

__all__ = ["Stage2Result", "TrainingRun", "check_provenance", "draw_samples", "finish_run",
           "state_hash", "train_run"]


def state_hash(mod: nn.Module) -> str:
    """A short hash of a module's weights (a stage-2 checkpoint records that of its P̂⁻¹)."""
    hsh = hashlib.sha256()
    for k, v in sorted(mod.state_dict().items()):
        hsh.update(k.encode())
        hsh.update(v.detach().cpu().to(torch.float64).numpy().tobytes())
    return hsh.hexdigest()[:16]


def draw_samples(system, cfg, gen: torch.Generator, dt) -> tuple[Tensor, Tensor]:
    """Training and validation points: uniform in the (joint) domain, with the fraction
    ``traj_fraction`` of each set replaced by states along the plant's trajectories
    (:func:`kkl_casadi.sampling.trajectory_points`)."""
    box = joint_domain(system)
    x_train = uniform_points(cfg["n_train"], box, gen, torch.float64)
    x_val = uniform_points(cfg["n_val"], box, gen, torch.float64)
    frac = float(cfg["traj_fraction"])
    if frac > 0:
        if getattr(system, "nu", 0):
            raise ConfigError("traj_fraction > 0 needs an autonomous system (the trajectories "
                              "of a system with inputs depend on the signal); set it to 0")
        for xs in (x_train, x_val):
            replace_by_trajectories(system, xs, frac, cfg["traj_horizon"], gen,
                                    speed_share=cfg["traj_speed"])
    return x_train.to(dt), x_val.to(dt)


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


def check_provenance(info_inv: nn.Module, system, Qm: np.ndarray, Rm: np.ndarray) -> None:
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


class TrainingRun:
    """One training: data, model, optimizer, history and the resumable checkpoint."""

    def __init__(self, system, info, Qm, Rm, variant, preset, seed, cfg, out, dev):
        spec = VARIANTS[variant]
        self.cfg, self.variant, self.seed, self.dev, self.Rm = cfg, variant, seed, dev, Rm
        dt = torch_dtype(cfg["dtype"])
        self.meta = _meta_for(system, Qm, Rm, variant, preset, seed, cfg, state_hash(info))
        # data (float64 draw, then cast: same points whatever the dtype)
        # samples of the domain, or with known inputs of domain × input_domain: joint points
        self.x_train, self.x_val = (v.to(dev) for v in draw_samples(system, cfg,
                                                                     generator(seed), dt))
        if not torch.isfinite(self.x_train).all():
            raise DataError("non-finite training points; check the domain")
        cfg_b = dict(cfg, poles=poles_arg(cfg["poles"]))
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
            self.ckpt = observer_path(out, variant)
            self.json_path = stage2_json_path(out, variant)
        self.observer = KKLObserver(self.model, variant, system=system, meta=self.meta)
        R_inv = torch.as_tensor(np.linalg.inv(Rm), dtype=dt, device=dev)
        self.ctx = LossContext(self.model, system.to_torch(), Cast(info), R_inv, spec["l_opt"],
                        w_gain=cfg["w_gain"], radius=cfg["radius"],
                        pde_state=cfg["w_pde_state"] > 0)
        self.shoot = self.shoot_val = None
        self.shoot_best: dict | None = None  # the phase's best weights on validation windows
        if cfg["shoot_iters"] > 0:
            from .shooting import shooting_data
            self.shoot = shooting_data(system, cfg, seed, dtype=dt, device=dev)
            self.shoot_val = shooting_data(system, cfg, seed, validation=True, dtype=dt,
                                           device=dev)

    @property
    def total(self) -> int:
        """Iterations of the whole training: Adam, LM steps, shooting iterations."""
        return self.cfg["iters"] + self.cfg["lm_steps"] + self.cfg["shoot_iters"]

    def resume(self) -> None:
        """Continue from (or return) a checkpoint with the same metadata."""
        if self.ckpt is None or not self.ckpt.is_file():
            return
        expect = {k: self.meta[k] for k in ("fingerprint", "Q", "R", "preset", "seed",
                                            "info_inv_hash")}
        m_old, st = _io.load_checkpoint(self.ckpt, CKPT_KIND, expect=expect,
                                        map_location=self.dev)
        if recorded_variant(m_old) != self.variant:
            raise CheckpointError(f"{self.ckpt} holds variant {recorded_variant(m_old)!r}, not "
                                  f"{self.variant!r}; use another --out directory or retrain")
        # an option added after the checkpoint was written had its default's effect there
        old_cfg = dict(ADDED_OPTIONS, **m_old.get("config", {}))
        new_cfg = json.loads(json.dumps(self.cfg))  # as recorded (lists, not tuples)
        diff = sorted(k for k in set(old_cfg) | set(new_cfg)
                      if old_cfg.get(k) != new_cfg.get(k))
        first = self.cfg["iters"] + self.cfg["lm_steps"]
        if diff and set(diff) <= set(SHOOT_KEYS) and int(st["iteration"]) <= first:
            # only the options of the phase the checkpoint has not reached: go on into it
            log.info("stage 2 %s: %s stopped before the trajectory-consistency phase, whose "
                     "options changed (%s); continuing it into the phase with the new ones",
                     self.variant, self.ckpt, ", ".join(diff))
        elif diff:
            raise CheckpointError(
                f"{self.ckpt} was trained with other stage-2 options ({', '.join(diff)}); use "
                "another --out directory or retrain")
        self.model.load_state_dict(st["model"])
        self.start, self.elapsed = int(st["iteration"]), float(st["train_seconds"])
        self.history = list(m_old.get("history", []))
        if st.get("optimizer"):
            self.opt.load_state_dict(st["optimizer"])
        self.lm_state = dict(st.get("lm") or {})
        self.shoot_best = st.get("shoot_best")
        if "restart" in m_old:
            self.meta["restart"] = m_old["restart"]
        if self.start >= self.total:  # e.g. a --jobs worker's
            log.debug("stage 2 %s: loaded the finished training in %s", self.variant,
                      self.ckpt)
        else:
            log.info("stage 2 %s: resuming the training in %s at iteration %d of %d",
                     self.variant, self.ckpt, self.start, self.total)

    def save(self, it: int, final: bool, secs: float) -> None:
        if self.ckpt is None:
            return
        m = dict(self.meta, history=self.history, done=final)
        state = {"model": self.model.state_dict(), "iteration": it, "train_seconds": secs,
                 "optimizer": self.opt.state_dict(), "lm": dict(self.lm_state)}
        if self.shoot_best is not None:
            state["shoot_best"] = self.shoot_best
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


def _batch_loss(run: TrainingRun, g: torch.Generator, l_opt) -> Tensor:
    """``w_pde ℓ_pde + w_inv ℓ_inv + w_opt ℓ_opt (+ w_pde_state ℓ_pde_state)`` on a
    mini-batch of training points and ball samples drawn from ``g``."""
    cfg, dev = run.cfg, run.dev
    idx = torch.randint(0, run.x_train.shape[0], (cfg["batch"],), generator=g)
    xb = run.x_train[idx.to(dev)]
    e = sample_ball(cfg["batch"], run.observer.nz, cfg["radius"], g).to(
        device=dev, dtype=xb.dtype)
    ls = run.ctx.losses(xb, e, l_opt=l_opt if cfg["w_opt"] > 0 else None)
    loss = cfg["w_pde"] * ls["l_pde"] + cfg["w_inv"] * ls["l_inv"]
    if "l_opt" in ls:
        loss = loss + cfg["w_opt"] * ls["l_opt"]
    if cfg["w_pde_state"] > 0:
        loss = loss + cfg["w_pde_state"] * ls["l_pde_state"]
    return loss


def _adam_step(run: TrainingRun, it: int, l_opt) -> Tensor:
    """One Adam step on a mini-batch of eq:loss_L; the batch and the ball samples of
    iteration ``it`` depend on (seed, it) only, so a resumed run reproduces an uninterrupted
    one."""
    cfg = run.cfg
    lr = _lr_at(cfg, it)
    for grp in run.opt.param_groups:
        grp["lr"] = lr
    loss = _batch_loss(run, generator(run.seed, mult=1_000_003, offset=it), l_opt)
    if not torch.isfinite(loss):
        raise DataError(f"stage 2 {run.variant}: non-finite loss at iteration {it}; lower lr "
                        "(options={'lr': ...}) or check P̂⁻¹ / the system on the domain")
    _optimizer_step(run, loss)
    return loss.detach()


def _optimizer_step(run: TrainingRun, loss: Tensor) -> None:
    """Backpropagate ``loss``, clip the gradient at ``grad_clip`` and step the optimizer."""
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    if run.cfg["grad_clip"]:
        torch.nn.utils.clip_grad_norm_(run.params, run.cfg["grad_clip"])
    run.opt.step()


def _polish_phase(run: TrainingRun, l_opt, bar, t0: float) -> None:
    """Levenberg–Marquardt steps after Adam (:mod:`.polish`), checkpointed every
    ``lm_chunk`` steps; the checkpoint's iteration counts Adam iterations, then LM steps."""
    from .polish import lm_polish
    cfg = run.cfg
    iters, steps = cfg["iters"], cfg["lm_steps"]
    k = min(max(run.start - iters, 0), steps)
    if k >= steps:
        return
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


def _shooting_loss(run: TrainingRun, k: int, l_opt) -> tuple[Tensor, Tensor]:
    """eq:loss_L on a mini-batch plus ℓ_traj on ``shoot_batch`` windows
    (:mod:`.shooting`), both drawn from (seed, k) alone; returns (loss, ℓ_traj)."""
    from .shooting import shooting_losses, shooting_windows, traj_objective, window_generator
    g = window_generator(run.seed, k)
    loss = _batch_loss(run, g, l_opt)
    windows = shooting_windows(run.shoot, run.cfg["shoot_batch"], g)
    l_traj = traj_objective(run.cfg, shooting_losses(run.model, run.shoot, *windows))
    return loss + l_traj, l_traj.detach()


def validation_traj_loss(run: TrainingRun, n: int = 256) -> dict[str, float]:
    """ℓ_traj's two means on a fixed set of windows of the validation trajectories."""
    from .shooting import shooting_losses, validation_windows
    out = {"l_traj": 0.0, "l_traj_latent": 0.0}
    was = run.model.training
    run.model.eval()
    traj, start = validation_windows(run.shoot_val, n, run.seed)
    with torch.no_grad():
        for a in range(0, n, 64):
            sl = shooting_losses(run.model, run.shoot_val, traj[a:a + 64], start[a:a + 64])
            for key in out:
                out[key] += float(sl[key]) * traj[a:a + 64].numel() / n
    run.model.train(was)
    return out


def _shooting_record(run: TrainingRun, it: int) -> None:
    """Append the validation ℓ_traj at iteration ``it`` to the history and keep the weights
    if they are the phase's best so far (the weighted sum of both means)."""
    from .shooting import traj_objective
    vals = validation_traj_loss(run)
    run.history.append({"iteration": it, "phase": "shooting", **vals})
    value = traj_objective(run.cfg, vals)
    if run.shoot_best is None or value < run.shoot_best["value"]:
        run.shoot_best = {"value": value, "iteration": it,
                          "model": {k: v.detach().clone() for k, v in
                                    run.model.state_dict().items()}}


def _shooting_phase(run: TrainingRun, l_opt, bar, t0: float) -> None:
    """Adam on eq:loss_L + ℓ_traj after the polish (:mod:`.shooting`), from fresh moments;
    checkpointed every ``ckpt_every`` iterations (at least ten times).  The checkpoint's
    iteration counts Adam iterations, LM steps, then these.  The weights kept are those of
    the lowest ``w_traj l_traj + w_traj_latent l_traj_latent`` on the validation windows
    among the phase's start, every ``val_every`` iterations and its end (the polished weights
    when the phase does not improve on them)."""
    cfg = run.cfg
    first = cfg["iters"] + cfg["lm_steps"]
    n = cfg["shoot_iters"]
    k0 = max(run.start - first, 0)
    if k0 >= n:
        return
    if k0 == 0:
        run.opt = torch.optim.Adam(run.params, lr=cfg["shoot_lr"])
        run.shoot_best = None
        _shooting_record(run, first)
    log.info("stage 2 %s: trajectory consistency, %d Adam iterations on %d windows of %g s "
             "each (ℓ_traj on validation windows %.3g)", run.variant, n - k0,
             cfg["shoot_batch"], cfg["shoot_window"], run.history[-1].get("l_traj", math.nan))
    lr_cfg = dict(cfg, lr=cfg["shoot_lr"], iters=n, warmup=0.0)
    # an iteration here costs a rollout: checkpoint at least ten times in the phase
    ckpt_every = min(cfg["ckpt_every"], max(1, n // 10))
    for k in range(k0, n):
        for grp in run.opt.param_groups:
            grp["lr"] = _lr_at(lr_cfg, k)
        loss, l_traj = _shooting_loss(run, k, l_opt)
        if not torch.isfinite(loss):
            raise DataError(f"stage 2 {run.variant}: non-finite loss at shooting iteration "
                            f"{k}; lower shoot_lr or shoot_window (options={{...}})")
        _optimizer_step(run, loss)
        done = k + 1
        if bar is not None:
            bar.update(1)
            if done % 10 == 0 or done == n:
                bar.set_postfix(l_traj=f"{float(l_traj):.3e}")
        if done % cfg["val_every"] == 0 or done == n:
            _shooting_record(run, first + done)
            log.info("stage 2 %s: shooting iteration %d of %d, ℓ_traj on validation windows "
                     "%.3g (latent %.3g)", run.variant, done, n, run.history[-1]["l_traj"],
                     run.history[-1]["l_traj_latent"])
        if done == n:
            best = run.shoot_best
            if best["iteration"] != first + n:
                run.model.load_state_dict(best["model"])
            run.shoot_best = {k: best[k] for k in ("value", "iteration")}  # weights: the model's
            log.info("stage 2 %s: kept the weights of shooting iteration %d of %d (validation "
                     "ℓ_traj %.3g)", run.variant, best["iteration"] - first, n, best["value"])
        if done % ckpt_every == 0 or done == n:
            run.save(first + done, False, run.elapsed + time.perf_counter() - t0)


def train_run(run: TrainingRun, progress: bool) -> None:
    """Adam iterations, the LM polish, then the trajectory-consistency phase, from
    ``run.start`` on (in place on ``run``)."""
    cfg, variant, info = run.cfg, run.variant, run.ctx.info.mod
    iters, l_opt = cfg["iters"], VARIANTS[variant]["l_opt"]
    total = run.total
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
            h = run.history[-1]
            log.info("stage 2 %s: iteration %d of %d, validation losses l_pde %.3g, "
                     "l_inv %.3g, l_opt %.3g (%.3g relative)", variant, done, iters,
                     h["l_pde"], h["l_inv"], h["l_opt"], h["l_opt_rel"])
        if done % cfg["ckpt_every"] == 0 or done == iters:
            run.save(done, False, run.elapsed + time.perf_counter() - t0)
    if run.start < total and cfg["lm_steps"] > 0:
        _polish_phase(run, l_opt, bar, t0)
    if run.start < total and cfg["shoot_iters"] > 0:
        _shooting_phase(run, l_opt, bar, t0)
    if bar is not None:
        bar.close()
    if run.start < total:
        run.elapsed += time.perf_counter() - t0
        run.start = total


def finish_run(run: TrainingRun, info: nn.Module, preset: str) -> Stage2Result:
    """The validation metrics of a trained run, its final checkpoint and ``stage2_*.json``."""
    cfg, variant = run.cfg, run.variant
    total = run.total
    run.model.eval()
    metrics = evaluate_losses(run.observer, info, run.Rm, run.x_val, radius=cfg["radius"],
                              seed=run.seed)
    last = run.history[-1] if run.history else {}
    if (cfg["lm_steps"] or cfg["shoot_iters"]) and (last.get("iteration") != total
                                                    or "l_pde" not in last):
        run.history.append({"iteration": total, **{k: metrics[k] for k in
                                                   ("l_pde", "l_inv", "l_opt", "l_opt_rel")}})
    if run.shoot_val is not None:
        metrics.update(validation_traj_loss(run))
        if run.shoot_best is not None:
            metrics["shoot_kept"] = int(run.shoot_best["iteration"] - cfg["iters"]
                                        - cfg["lm_steps"])
        shots = [h for h in run.history if h.get("phase") == "shooting"]
        if shots:  # the polished weights' ℓ_traj, before the phase
            metrics["l_traj_start"] = shots[0]["l_traj"]
    metrics.update(train_seconds=run.elapsed, variant=variant, name=variant,
                   iters=cfg["iters"], lm_steps=cfg["lm_steps"], shoot_iters=cfg["shoot_iters"],
                   lm_accepted=int(run.lm_state.get("accepted", 0)), preset=preset)
    if "restart" in run.meta:
        metrics["restart"] = run.meta["restart"]
    if run.ckpt is not None:
        run.save(total, True, run.elapsed)
        _io.atomic_write_json(run.json_path, metrics)
    return Stage2Result(run.observer, metrics)
