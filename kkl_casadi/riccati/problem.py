"""The stage-1 least-squares problem, bound once (:class:`Problem`): samples of the domain
(eq:dataset), equilibria and their ARE solutions, Riccati targets along characteristics, and
every loss term (:meth:`Problem.adam_loss`, :meth:`Problem.polish_loss`, :meth:`Problem.lm_rows`,
:meth:`Problem.val_loss`); :func:`init_model`, the SPD network about its reference matrix.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch

from ..device import resolve_device
from ..errors import ConfigError
from .view import stage1_view
from ..sampling import replace_by_trajectories, uniform_points
from ..options.stage1 import lm_sizes
from ..seeding import generator, no_global_rng
from .gram import FactoredBlock, FactoredRows
from .metrics import _batched, _check_system_on, grid_points, _grid_size
from .network import InfoInvNet, _as_domain
from .pdre import pdre_residual, pdre_rho
from .targets import riccati_targets

log = logging.getLogger(__name__)
Tensor = torch.Tensor

__all__ = ["Problem", "init_model"]

# offsets of the derived random streams (seed · mult + offset), one per use
_INIT, _TARGETS = 1, 31337
_EPOCH_PERM, _SUP_PERM, _LM_ROWS = 100003, 7919, 1_000_033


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


class Problem:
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
        # frozen for a system with known inputs (kkl_casadi.riccati.view)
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
        _check_system_on(self.st, torch.as_tensor(grid_points(self.lower, self.upper,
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
        if keep.any():
            log.info("stage 1: %d of %d Riccati targets (P⁻¹ integrated along the plant's "
                     "trajectories) supervise the fit, %d of them started at an equilibrium; "
                     "the others have too short a history inside the domain to be trusted",
                     self.sup_info["valid"], cfg["sup_n"], self.sup_info["from_eq"])
        else:
            log.info("stage 1: none of the %d Riccati targets is usable (no trajectory stays "
                     "inside the domain long enough); P̂⁻¹ is fitted to the PDRE alone",
                     cfg["sup_n"])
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
        return FactoredRows(model, blocks, solver=cfg["lm_solver"])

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


def init_model(problem: Problem, cfg: dict, seed: int) -> InfoInvNet:
    """The SPD network around ``problem.ref``, anchored at the first detectable equilibrium,
    weights from the seed (torch's global RNG untouched)."""
    anchor = problem.fit[0].x if (cfg["anchor"] and problem.fit) else None
    with no_global_rng():
        model = InfoInvNet(problem.nx, (problem.lower, problem.upper), hidden=cfg["hidden"],
                           ref=problem.ref, anchor=anchor,
                           n_in=problem.n_in if problem.n_in != problem.nx else None)
    model.reset_parameters(generator(seed, offset=_INIT))
    return model
