"""Stage 1 training: :func:`train_info` fits ``P̂⁻¹(x; θ_P)`` to the inverse PDRE.

The work is a few small steps, each a function of this module:

1. :func:`_resolve_preset` — the options (:data:`~.presets.PRESETS`, checked);
2. :class:`_Problem` — the least-squares problem bound once: samples of the domain
   (eq:dataset), equilibria and their ARE solutions, Riccati targets along characteristics,
   and every loss term (:meth:`_Problem.adam_loss`, :meth:`_Problem.polish_loss`,
   :meth:`_Problem.lm_rows`, :meth:`_Problem.val_loss`);
3. :func:`_init_model` — the SPD network around its reference matrix;
4. :class:`_Run` — the resumable training state and its checkpoint;
5. :func:`_adam_phase`, then :func:`~.polish._polish` (L-BFGS or Levenberg–Marquardt);
6. :func:`_finish` — the best weights in float64 and :func:`~.metrics.stage1_metrics` on a
   held-out sample, returned as a :class:`Stage1Result`.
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

from ..device import resolve_device
from ..errors import CheckpointError, ConfigError, DataError
from ..systems.frozen import stage1_view
from ..sampling import replace_by_trajectories, uniform_points
from ..seeding import check_seed, generator, no_global_rng
from ..storage import atomic_write_json, load_checkpoint, save_checkpoint
from ..weights import check_weights, same_weight
from .checkpoint import CHECKPOINT_NAME, KIND, METRICS_NAME
from .gram import FactoredBlock, FactoredRows
from .metrics import _batched, _check_system_on, _grid, _grid_size, stage1_metrics
from .network import InfoInvNet, _as_domain
from .pdre import pdre_residual, pdre_rho, pdre_terms
from .polish import _lbfgs_chunks, _lm_chunks, _polish
from .presets import _DTYPES, PRESETS
from .targets import riccati_targets

log = logging.getLogger(__name__)
Tensor = torch.Tensor

__all__ = ["Stage1Result", "train_info"]

# offsets of the derived random streams (seed · mult + offset), one per use
_INIT, _TARGETS = 1, 31337
_EPOCH_PERM, _SUP_PERM, _LM_ROWS = 100003, 7919, 1_000_033

#: options added after checkpoints were first written, with the value an older checkpoint
#: was trained under (it resumes when the run keeps that value)
_ADDED_OPTIONS = {"traj_fraction": 0.0, "traj_horizon": 30.0, "traj_speed": 0.0,
                  "val_metric": "plain", "lm_max_rows": 0}


def lm_sizes(cfg, nx: int) -> tuple[int, int]:
    """Residual and Riccati-target samples of one LM step for a plant with ``nx`` states.

    One sample gives nx(nx + 1)/2 rows of the Gram matrix J Jᵀ. When ``lm_max_rows`` > 0 and
    (``lm_rows`` + ``lm_sup_rows``)·nx(nx + 1)/2 exceeds it, both counts shrink in proportion
    (each at least 1): the Gram product grows with the square of the rows and its Cholesky
    factor with the cube, so uncapped a step's cost grows with nx⁴ to nx⁶.
    """
    n_res, n_sup, cap = cfg["lm_rows"], cfg["lm_sup_rows"], cfg["lm_max_rows"]
    m = nx * (nx + 1) // 2
    if cap and (n_res + n_sup) * m > cap:
        scale = cap / ((n_res + n_sup) * m)
        n_res, n_sup = max(1, int(n_res * scale)), max(1, int(n_sup * scale))
    return n_res, n_sup


def _as_trained(old: dict, new: dict, nx: int) -> dict:
    """The options a stage 1 recorded in ``old`` was trained under, keys added since filled in
    (``_ADDED_OPTIONS``). A run from before ``lm_max_rows`` had no cap: it counts as trained
    under the new cap when that cap leaves its LM sizes unchanged."""
    full = dict(_ADDED_OPTIONS, **old)
    if "lm_max_rows" not in old:
        capped = dict(full, lm_max_rows=new["lm_max_rows"])
        if lm_sizes(capped, nx) == lm_sizes(full, nx):
            full["lm_max_rows"] = capped["lm_max_rows"]
    return full


class Stage1Result(NamedTuple):
    """What :func:`train_info` returns (unpacks as ``info_inv, metrics``).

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
        ``val_metric``, ``lm_max_rows``, ``lm_step_samples`` (residual and target samples of
        one LM step, :func:`lm_sizes`), ``riccati_targets`` (``n``, ``valid``,
        ``from_eq``) and ``polish_evals``.
    """

    info_inv: InfoInvNet
    metrics: dict


def _resolve_preset(preset: str | Mapping, overrides: Mapping | None, dtype=None) -> dict:
    """The training options: a preset (name or dict updating \"quick\"), the overrides and
    the dtype, each checked."""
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
    for k in ("lm_rows", "lm_sup_rows", "lm_max_rows"):
        lo = 0 if k == "lm_max_rows" else 1
        if isinstance(cfg[k], bool) or int(cfg[k]) != cfg[k] or int(cfg[k]) < lo:
            raise ConfigError(f"{k} must be an integer >= {lo}, got {cfg[k]!r}"
                              + (" (0: no cap)" if lo == 0 else ""))
        cfg[k] = int(cfg[k])
    if cfg["val_metric"] not in ("plain", "relative"):
        raise ConfigError(f"val_metric must be 'plain' or 'relative', got "
                          f"{cfg['val_metric']!r}")
    if cfg["lm_gram"] not in _DTYPES:
        raise ConfigError(f"lm_gram must be one of {sorted(_DTYPES)}, got {cfg['lm_gram']!r}")
    if not (cfg["lm_mu"] > 0 and math.isfinite(cfg["lm_mu"])):
        raise ConfigError(f"lm_mu must be a positive finite float, got {cfg['lm_mu']!r}")
    cfg["hidden"] = [int(h) for h in cfg["hidden"]]
    frac, hor = cfg["traj_fraction"], cfg["traj_horizon"]
    for k in ("traj_fraction", "traj_speed"):
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
            raise ConfigError(f"{k} must be a number in [0, 1], got {v!r}")
    if isinstance(hor, bool) or not isinstance(hor, (int, float)) or not (
            hor > 0 and math.isfinite(hor)):
        raise ConfigError(f"traj_horizon must be a positive finite number of seconds, got "
                          f"{hor!r}")
    cfg["traj_fraction"], cfg["traj_horizon"] = float(frac), float(hor)
    cfg["traj_speed"] = float(cfg["traj_speed"])
    if dtype is not None:
        if isinstance(dtype, str):
            if dtype not in _DTYPES:
                raise ConfigError(f"dtype must be float32 or float64, got {dtype!r}")
            cfg["dtype"] = dtype
        elif dtype in (torch.float32, torch.float64):
            cfg["dtype"] = "float32" if dtype == torch.float32 else "float64"
        else:
            raise ConfigError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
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
    meta = {"system": getattr(system, "name", "?"),
            "fingerprint": str(getattr(system, "fingerprint", "")),
            "nx": int(system.nx), "ny": int(system.ny),
            "Q": Qn.tolist(), "R": Rn.tolist(), "architecture": net_cfg,
            "preset": cfg, "seed": int(seed)}
    if getattr(system, "nu", 0):  # P̂⁻¹(x, u): the joint point (x, u) is the input
        meta["nu"] = int(system.nu)
        meta["input_domain"] = [np.asarray(b, float).tolist() for b in system.input_domain]
    return meta


class _Problem:
    """The stage-1 least-squares problem, bound once.

    Holds the float64 sources — training / validation samples of the domain (eq:dataset),
    the equilibria with an ARE solution (``fit``), the Riccati targets Π along characteristics
    (:func:`~.targets.riccati_targets`) — and, after :meth:`bind`, their copies in the
    training dtype on the device.  The loss terms are methods of the model.
    """

    def __init__(self, system, Qn, Rn, cfg, seed, equilibria, device):
        self.system, self.cfg, self.seed = system, cfg, int(seed)
        self.Qn, self.Rn = Qn, Rn
        self.nx = int(system.nx)
        # the samples are states, or joint points (x, u) of domain × input_domain with u
        # frozen for a system with known inputs (kkl_casadi.systems.frozen)
        self.st = stage1_view(system)
        self.n_in = self.st.n_in
        self.lower, self.upper = _as_domain(self.st.domain, self.n_in)
        self.dev = resolve_device(device)
        self.qn = float(np.sum(Qn ** 2)) or 1.0
        # data (eq:dataset), seeded; regenerated identically on resume
        g = generator(seed)
        lo, hi = torch.as_tensor(self.lower), torch.as_tensor(self.upper)
        box = (self.lower, self.upper)
        self.x_tr = uniform_points(cfg["n_train"], box, g)
        self.x_va = uniform_points(cfg["n_val"], box, g)
        if cfg["traj_fraction"] > 0:  # a share along the plant's trajectories (after the
            # uniform draws: with 0 nothing else is drawn)
            if self.n_in != self.nx:
                raise ConfigError("traj_fraction > 0 needs an autonomous system (the "
                                  "trajectories of a system with inputs depend on the "
                                  "signal); set it to 0")
            for xs in (self.x_tr, self.x_va):
                replace_by_trajectories(system, xs, cfg["traj_fraction"], cfg["traj_horizon"],
                                        g, speed_share=cfg["traj_speed"])
        _check_system_on(self.st, self.x_tr, "the training samples")
        _check_system_on(self.st, torch.as_tensor(_grid(self.lower, self.upper,
                                                        _grid_size(self.n_in, 21))),
                         "a grid of the domain")
        self.eqs = self.st.equilibria(Qn, Rn, equilibria)
        for e in self.eqs:
            if e.S is None:
                log.warning("%s: %s", getattr(system, "name", "system"), e.note)
        self.fit = [e for e in self.eqs if e.S is not None]
        self.ref = _reference(self.eqs if cfg["ref_are"] else [], self.st, self.x_tr, Qn, Rn)
        self.targets, self._box = None, (lo, hi)
        self.sup_info = {"n": 0, "valid": 0, "from_eq": 0}
        # LM rows: upper triangles, off-diagonal entries × √2 (‖·‖² is the Frobenius norm²)
        iu = torch.triu_indices(self.nx, self.nx)
        self.iu = iu.to(self.dev)
        self.iu_w = torch.where(iu[0] == iu[1], 1.0, math.sqrt(2.0)).to(torch.float64)

    def prepare_targets(self) -> None:
        """Integrate the Riccati targets (seconds to minutes): only when training runs."""
        if self.targets is None and self.sup_info["n"] == 0:
            self.targets = self._riccati_targets(*self._box)

    def _riccati_targets(self, lo, hi):
        cfg = self.cfg
        self.sup_info = {"n": 0, "valid": 0, "from_eq": 0}
        if cfg["sup_weight"] <= 0:
            return None
        gs = generator(self.seed, offset=_TARGETS)
        xs0 = uniform_points(cfg["sup_n"], (lo, hi), gs)
        if cfg["traj_fraction"] > 0:  # targets started on the trajectories too
            replace_by_trajectories(self.system, xs0, cfg["traj_fraction"],
                                    cfg["traj_horizon"], gs, speed_share=cfg["traj_speed"])
        tg = riccati_targets(self.st, xs0, self.Qn, self.Rn, domain=(self.lower, self.upper),
                             equilibria=[(e.x, e.S) for e in self.fit], pi0=self.ref,
                             T=cfg["sup_T"], dt=cfg["sup_dt"], tol=cfg["sup_tol"])
        keep = tg["valid"]
        self.sup_info = {"n": cfg["sup_n"], "valid": int(keep.sum()),
                         "from_eq": int((keep & tg["from_eq"]).sum())}
        log.info("stage 1: %d of %d Riccati targets valid (%d from an equilibrium)",
                 int(keep.sum()), cfg["sup_n"], int(tg["from_eq"].sum()))
        return tg if bool(keep.any()) else None

    def bind(self, dt: torch.dtype) -> None:
        """(Re)make every tensor the losses use in dtype ``dt`` on the device."""
        dev, nx = self.dev, self.nx
        self.Qt = torch.as_tensor(self.Qn, dtype=dt, device=dev)
        self.Rt = torch.as_tensor(self.Rn, dtype=dt, device=dev)
        fit = self.fit
        self.xe = torch.as_tensor(np.stack([e.x for e in fit]) if fit
                                  else np.zeros((0, self.n_in)),
                                  dtype=dt, device=dev)
        self.Se = torch.as_tensor(np.stack([e.S for e in fit]) if fit
                                  else np.zeros((0, nx, nx)), dtype=dt, device=dev)
        self.Se_n = self.Se.square().sum((-1, -2)) if fit else None
        self.x_tr_d, self.x_va_d = self.x_tr.to(dev, dt), self.x_va.to(dev, dt)
        self.sup_x = self.sup_P = self.sup_n2 = None
        if self.targets is not None:
            keep = self.targets["valid"]
            self.sup_x = self.targets["x"][keep].to(dev, dt)
            self.sup_P = self.targets["Pi"][keep].to(dev, dt)
            self.sup_n2 = self.sup_P.square().sum((-1, -2))
        self.iu_wd = self.iu_w.to(dev, dt)

    @property
    def use_eq(self) -> bool:
        return bool(self.fit) and self.cfg["eq_weight"] > 0

    # ---- loss terms --------------------------------------------------------------------
    def _res_weighted(self, model, xb):
        """Per sample ‖ϱ‖² (eq:P_residual) divided by the size of ϱ's terms (detached) to
        the power ``res_norm``."""
        st, cfg, qn = self.st, self.cfg, self.qn
        r, Pi = pdre_residual(model, st, xb, self.Qt, self.Rt, return_value=True)
        r2 = r.square().sum((-1, -2))
        if cfg["res_norm"] > 0:
            with torch.no_grad():
                A_, C_ = st.A(xb), st.C(xb)
                PiAt = Pi @ A_.transpose(-1, -2)
                PiGPi = Pi @ C_.transpose(-1, -2) @ torch.linalg.solve(self.Rt, C_) @ Pi
                LfPi = PiAt + PiAt.transpose(-1, -2) - PiGPi + self.Qt - r
                fro = torch.linalg.matrix_norm
                scale = (1.0 + (2 * fro(PiAt) + fro(PiGPi) + fro(LfPi)) / math.sqrt(qn)) ** 2
            return r2 / scale ** cfg["res_norm"]
        return r2

    def res_loss(self, model, xb):
        """Mean ‖ϱ‖²/‖Q‖², per sample weighted as in :meth:`_res_weighted`."""
        return self._res_weighted(model, xb).mean() / self.qn

    def eq_loss(self, model):
        """``w_eq Σ ‖P̂⁻¹(x_e) − S_e‖²/‖S_e‖²`` over the detectable equilibria."""
        d = (model(self.xe) - self.Se).square().sum((-1, -2)) / self.Se_n
        return self.cfg["eq_weight"] * d.sum()

    def adam_loss(self, model, xb, idx_sup):
        """The mini-batch loss of :func:`train_info` (residual + ARE + supervised term)."""
        loss = self.res_loss(model, xb)
        if self.use_eq:
            loss = loss + self.eq_loss(model)
        if idx_sup is not None:
            d = (model(self.sup_x[idx_sup]) - self.sup_P[idx_sup]).square().sum((-1, -2)) \
                / self.sup_n2[idx_sup]
            loss = loss + self.cfg["sup_weight"] * d.mean()
        return loss

    def polish_loss(self, model, x_po, terms):
        """eq:optimization_P as stated (plain mean ‖ϱ‖²) on a fixed sample, + the ARE term,
        + ``polish_sup`` × the supervised term on all Riccati targets."""
        r = pdre_residual(model, self.st, x_po, self.Qt, None, terms=terms)
        loss = r.square().sum((-1, -2)).mean() / self.qn
        if self.use_eq:
            loss = loss + self.eq_loss(model)
        if self.sup_x is not None and self.cfg["polish_sup"] > 0:
            d = (model(self.sup_x) - self.sup_P).square().sum((-1, -2)) / self.sup_n2
            loss = loss + self.cfg["polish_sup"] * d.mean()
        return loss

    def _res_row(self, P, LfP, Ax, G):
        return pdre_rho(P, LfP, Ax, G, self.Qt)[self.iu[0], self.iu[1]] * self.iu_wd

    def _value_row(self, P, _, target, norm):
        return (P - target)[self.iu[0], self.iu[1]] * self.iu_wd / norm

    def lm_rows(self, model, k, x_po, terms) -> FactoredRows:
        """The rows of :meth:`polish_loss` as a sum of squares for Levenberg–Marquardt step
        ``k``: ϱ on a random subset of the polish sample, P̂⁻¹ − Π on a subset of the targets,
        P̂⁻¹(x_e) − S_e; the subsets are drawn from (seed, k), so a resume is exact."""
        cfg, dev = self.cfg, self.dev
        gk = generator(self.seed, mult=_LM_ROWS, offset=k)
        n_res, n_sup = lm_sizes(cfg, self.nx)
        ir = torch.randperm(x_po.shape[0], generator=gk)[:n_res].to(dev)
        fx, Ax, G = (t[ir] for t in terms)
        blocks = [FactoredBlock(self._res_row, x_po[ir], fx, (Ax, G),
                                1.0 / math.sqrt(ir.numel() * self.qn))]
        if self.sup_x is not None and cfg["polish_sup"] > 0:
            js = torch.randperm(self.sup_x.shape[0], generator=gk)[:n_sup].to(dev)
            blocks.append(FactoredBlock(self._value_row, self.sup_x[js], None,
                                        (self.sup_P[js], self.sup_n2[js].sqrt()),
                                        math.sqrt(cfg["polish_sup"] / js.numel())))
        if self.use_eq:
            blocks.append(FactoredBlock(self._value_row, self.xe, None,
                                        (self.Se, self.Se_n.sqrt()),
                                        math.sqrt(cfg["eq_weight"])))
        return FactoredRows(model, blocks)

    def val_loss(self, model) -> float:
        """Mean ‖ϱ‖²/‖Q‖² (+ ARE term) on the validation samples: picks the weights.  Plain
        (``val_metric="plain"``) or weighted per sample as the Adam residual term
        (``"relative"``)."""
        with torch.no_grad():
            if self.cfg["val_metric"] == "relative":
                r2 = _batched(lambda xb: self._res_weighted(model, xb), self.x_va_d)
            else:
                r2 = _batched(lambda xb: pdre_residual(model, self.st, xb, self.Qt, self.Rt)
                              .square().sum((-1, -2)), self.x_va_d)
            v = float(r2.mean()) / self.qn
            if self.use_eq:
                v += float(self.eq_loss(model))
        return v


def _init_model(problem: _Problem, cfg: dict, seed: int) -> InfoInvNet:
    """The SPD network around ``problem.ref``, anchored at the first detectable equilibrium,
    weights from the seed (torch's global RNG untouched)."""
    anchor = problem.fit[0].x if (cfg["anchor"] and problem.fit) else None
    with no_global_rng():
        model = InfoInvNet(problem.nx, (problem.lower, problem.upper), hidden=cfg["hidden"],
                           ref=problem.ref, anchor=anchor,
                           n_in=problem.n_in if problem.n_in != problem.nx else None)
    model.reset_parameters(generator(seed, offset=_INIT))
    return model


class _Run:
    """The resumable state of one training: counters, best weights, optimizers, checkpoint."""

    def __init__(self, model, cfg, meta, out):
        self.model, self.cfg, self.meta = model, cfg, meta
        self.opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
        self.state = {"epoch": 0, "best_val": math.inf, "best_epoch": -1, "bad_epochs": 0,
                      "seconds": 0.0, "history": [], "completed": False, "adam_done": False,
                      "polish_evals": 0, "polish_done": False, "polish_history": [],
                      "lm_mu": None}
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
        old = _as_trained(meta.get("preset") or {}, new, self.meta["nx"])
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
        log.info("resumed stage 1 from %s at epoch %d", self.ckpt, self.state["epoch"])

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


def _adam_epoch(problem: _Problem, run: _Run, ep: int, n_it: int, total_it: int, grow) -> float:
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


def _adam_phase(problem: _Problem, run: _Run, max_epochs: int, progress: bool) -> int:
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


def _polish_phase(problem: _Problem, run: _Run, units, progress: bool):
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
        step = _lm_chunks(model, state, lambda k: problem.lm_rows(model, k, x_po, terms),
                          cfg["lm_gram"])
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


def _saved_metrics(out, cfg, seed, Qn, Rn, nx) -> dict | None:
    """The ``stage1.json`` of a finished run made with these options, or None."""
    path = Path(out) / METRICS_NAME if out is not None else None
    if path is None or not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    # stage1.json has no LM sizes; they are this preset's, as the checkpoint's resume checked
    recorded = dict({k: m[k] for k in _ADDED_OPTIONS if k in m}, lm_rows=cfg["lm_rows"],
                    lm_sup_rows=cfg["lm_sup_rows"])
    trained = _as_trained(recorded, cfg, nx)
    same = (m.get("completed") is True and m.get("seed") == seed
            and m.get("preset") == cfg["name"] and m.get("n_train") == cfg["n_train"]
            and all(trained[k] == cfg[k] for k in _ADDED_OPTIONS)
            and same_weight(m.get("Q"), Qn) and same_weight(m.get("R"), Rn))
    return m if same else None


def _finish(problem: _Problem, run: _Run, cfg, seed, equilibria, completed, out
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
                    "lm_max_rows": cfg["lm_max_rows"],
                    "lm_step_samples": list(lm_sizes(cfg, problem.nx)),
                    "riccati_targets": problem.sup_info,
                    "polish_evals": int(state["polish_evals"])})
    if out is not None:
        atomic_write_json(Path(out) / METRICS_NAME, metrics)
    return Stage1Result(final, metrics)


def train_info(system, Q: Any = 1.0, R: Any = 1.0, *, preset: str | Mapping = "quick",
               seed: int = 0, out: str | Path | None = None, device: str = "cpu",
               dtype: torch.dtype | str | None = None, progress: bool = True,
               resume: bool = True, equilibria: Sequence | None = None,
               overrides: Mapping | None = None, stop_after: int | None = None
               ) -> Stage1Result:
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
    subsampled Levenberg–Marquardt steps (``"lm"``, the paper preset; :data:`PRESETS`).  Early
    stopping (and the choice of the best weights in the polish) uses the plain mean
    ``‖ϱ‖²/‖Q‖²`` (+ ARE term) on the validation set, the quantity reported as
    ``pdre_residual_rel``.

    For a system with known inputs the network is ``P̂⁻¹(x, u)``, sampled on
    ``domain × input_domain`` and trained on the PDRE with the input frozen (the quasi-static
    approximation, :mod:`kkl_casadi.systems.frozen`); the equilibria are those of the system
    frozen at the centre of ``input_domain``.

    Parameters
    ----------
    system : SymbolicSystem
    Q, R : weights (Q ⪰ 0, R ≻ 0; scalars mean multiples of I).
    preset : "smoke" | "quick" | "paper" | dict
        See :data:`PRESETS`; a dict updates "quick".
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
    overrides : dict, optional
        Preset entries to change (e.g. ``{"epochs": 10}``), applied after the plant's
        ``system.stage1_options``.
    stop_after : int, optional
        Run at most this many units in this call (Adam epochs, then polish chunks of
        ``polish_chunk`` iterations), then checkpoint and return (resumable).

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
    cfg = _resolve_preset(preset, dict(getattr(system, "stage1_options", None) or {},
                                       **(overrides or {})), dtype)
    seed = check_seed(seed)
    Qn, Rn = check_weights(Q, R, int(system.nx), int(system.ny))
    t_setup = time.perf_counter()
    problem = _Problem(system, Qn, Rn, cfg, seed, equilibria, device)
    model = _init_model(problem, cfg, seed)
    meta = _meta(system, Qn, Rn, cfg, seed, model.config())
    model = model.to(device=problem.dev, dtype=_DTYPES[cfg["dtype"]])
    run = _Run(model, cfg, meta, out)
    if resume:
        run.resume()
    if run.state["completed"]:
        saved = _saved_metrics(out, cfg, seed, Qn, Rn, problem.nx)
        if saved is not None:  # a finished run: nothing to train or to measure again
            return Stage1Result(_final_net(run), saved)
    problem.prepare_targets()
    problem.bind(_DTYPES[cfg["dtype"]] if not run.state["adam_done"] else torch.float64)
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
