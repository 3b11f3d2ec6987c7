"""A KKL observer with fixed linear latent dynamics, its maps fitted by regression.

The classical numerical KKL design (Ramos et al., CDC 2020; Buisson-Fenet et al., 2023), the
baseline the paper's learned latent dynamics are meant to improve on: fix

.. math::

    \\dot z = F z + G y, \\qquad F = -\\mathrm{diag}(\\lambda), \\quad G_i = \\lambda_i,

per output (``ny`` identical banks of first-order filters with unit DC gain, so ``z`` is in
the units of ``y``), simulate the plant from the init box, filter its noise-free output
exactly, and after the transient (``t ≥ burn``, where ``z(t) = T(x(t))`` up to
``e^{-λ_min · burn}``) fit the maps by least squares on the pairs ``(x(t), z(t))``:

.. math::

    \\min_{\\hat\\tau} \\sum \\|\\hat\\tau(z) - x\\|^2, \\qquad
    \\min_{\\hat T} \\sum \\|\\hat T(x) - z\\|^2 .

The observer runs the same filter on the measurements from ``z_0 = T̂(x̂_0)`` and returns
``x̂ = τ̂(z)``.  Its latent error obeys ``ė_z = F e_z`` exactly, whatever the maps, so it
forgets every initial guess at the rate ``λ_min`` (contracting by construction); its error is
the regression error of ``τ̂`` on the attractor and the measurement noise that ``z`` lets
through, amplified by ``∂τ̂/∂z``.  Unlike ``kkl_heuristic`` (same kind of ``F``, ``T̂`` fitted
to the PDE residual ℓ_pde on samples) it needs no PDE: the latent state is the filter's own
output, so the maps carry no bias from an inexact PDE fit.  The eigenvalues trade the two
errors (faster filters: smaller regression error, more noise): a run chooses them on
validation trajectories (:func:`train_regression_kkl`), ``benchmarks/bench_regress.py``
compares given banks.

Public API: :func:`fit_regression_kkl` (given rates), :func:`train_regression_kkl` (a run's:
the rates chosen), the observer :class:`RegressionKKL` (``save``) and
:func:`load_regression_kkl`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError, KKLError
from ..observer import Observer, sample_steps
from ..options import torch_dtype
from ..seeding import check_seed, generator, no_global_rng
from ..storage import load_checkpoint, remove_empty_dirs, save_checkpoint
from .maps import ScaledMLP

Tensor = torch.Tensor
log = logging.getLogger(__name__)

__all__ = ["FilterBank", "RegressionKKL", "candidate_banks", "default_eigenvalues", "filter_bank",
           "filter_outputs", "fit_regression_kkl", "load_regression_kkl", "output_rate",
           "train_regression_kkl"]

# seed streams of the training data and of the networks (distinct from the evaluation's
# initial states, which are drawn with the test seed itself)
_DATA_STREAM = (1_000_003, 424_242)
_NET_STREAM = (1_000_033, 515_151)


def default_eigenvalues(nx: int, lam_min: float = 0.2, lam_max: float = 2.0) -> np.ndarray:
    """``2 nx + 1`` rates ``λ`` spaced geometrically in ``[lam_min, lam_max]``.

    ``2 nx + 1`` distinct real eigenvalues per output is the generic injectivity count of the
    KKL existence results (Andrieu–Praly 2006, with real eigenvalues).
    """
    return np.geomspace(lam_min, lam_max, 2 * int(nx) + 1)


def filter_bank(eigenvalues: Any, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """The diagonal ``F`` (as its diagonal, ``(nz,)``) and ``G`` ``(nz, ny)`` of the filters.

    ``z`` is ordered output by output: entry ``j·m + i`` filters ``y_j`` with rate ``λ_i``
    (``m`` eigenvalues, ``nz = ny·m``), ``F = −λ_i`` and ``G = λ_i`` there.
    """
    lam = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
    if lam.size < 1 or not np.all(np.isfinite(lam)) or np.any(lam <= 0):
        raise ConfigError(f"eigenvalues must be positive finite filter rates λ (F = −λ is "
                          f"Hurwitz), got {lam.tolist()}")
    if np.unique(lam).size != lam.size:
        raise ConfigError(f"eigenvalues must be distinct (an injective T needs distinct "
                          f"filters), got {lam.tolist()}")
    m = lam.size
    f_diag = np.tile(-lam, ny)
    g = np.zeros((ny * m, ny))
    for j in range(ny):
        g[j * m:(j + 1) * m, j] = lam
    return f_diag, g


def filter_outputs(y: Tensor, f_diag: Tensor, g: Tensor, dt: float, z0: Tensor) -> Tensor:
    """Run ``ż = F z + G y`` through the samples ``y`` ``(B, N, ny)``, exactly.

    y is linear between samples (the causal scheme of the continuous-time observers, the step
    [t_k, t_{k+1}] taken once y_{k+1} has arrived).  For a diagonal ``F = −diag(λ)``, with
    ``a = e^{−λ dt}``, the exact first-order-hold step is

    .. math::

        z_{k+1} = a z_k + G (b_0 y_k + b_1 (y_{k+1} - y_k)), \\qquad
        b_0 = \\frac{1 - a}{λ}, \\quad
        b_1 = \\frac{1}{λ} - \\frac{1 - a}{λ^2 dt}.

    ``dt`` is the sample period or the N − 1 step lengths
    (:func:`~kkl_casadi.observer.sample_steps`; then ``a``, ``b_0``, ``b_1`` per step).
    Returns ``(B, N, nz)``, ``z[:, 0] = z0``.

    The coefficients are computed in float64 and then rounded to the dtype of ``y``: ``b_1``
    without the cancellation of its two nearly equal terms (``b_1 ≈ dt/2``, while the
    rounding ``ε`` of ``a`` makes the direct formula off by ``ε/(λ² dt)``, a relative
    ``2ε/(λ dt)²``: no digit left in float32 for ``λ dt`` near ``√ε``), and ``b_0 = (1 − a)/λ``
    from the rounded ``a``, so that the step keeps the DC gain ``G/λ`` of the filter in the
    dtype it runs in.
    """
    lam = (-f_diag).detach().to(device="cpu", dtype=torch.float64)
    steps = sample_steps(dt, y.shape[1], who="filter_outputs")
    # one row of coefficients per step (a single row, broadcast, for a uniform dt)
    h = torch.as_tensor([steps] if isinstance(steps, float) else steps,
                        dtype=torch.float64).unsqueeze(-1)           # (S, 1)
    x = lam * h                                                       # (S, nz)
    like = dict(dtype=y.dtype, device=y.device)
    a = torch.exp(-x).to(**like)
    b0 = (1.0 - a.to(device="cpu", dtype=torch.float64)) / lam   # 1 − a: exact for a ≥ ½
    om = -torch.expm1(-x)                               # 1 − e^{−x}, to full precision
    # b1 = ∫₀^dt e^{−λ(dt−s)} s/dt ds = (x − (1 − e^{−x})) / (λ x) = dt Σ_m (−x)^m / (m+2)!;
    # the series (to m = 9, its remainder below 1e-18 relative) where x < 0.1, the closed
    # form (relative error about 2·eps/x) above
    series = torch.zeros_like(x)
    for m in range(9, -1, -1):
        series = 1.0 / math.factorial(m + 2) - x * series
    b1 = torch.where(x < 0.1, h * series, (x - om) / (lam * x))
    b0, b1 = b0.to(**like), b1.to(**like)
    if b0.shape[0] == 1:                                # uniform: (nz,) coefficients
        a, b0, b1 = a[0], b0[0], b1[0]
    B, N = y.shape[0], y.shape[1]
    if b0.ndim == 1:
        gy0 = y[:, :-1] @ (b0.unsqueeze(-1) * g).transpose(0, 1)   # (B, N-1, nz): y_k's term
        gy1 = (y[:, 1:] - y[:, :-1]) @ (b1.unsqueeze(-1) * g).transpose(0, 1)  # the slope's
    else:                                               # (b_i G y)_j = b_ij (G y)_j per step
        gy0 = b0 * (y[:, :-1] @ g.transpose(0, 1))
        gy1 = b1 * ((y[:, 1:] - y[:, :-1]) @ g.transpose(0, 1))
    z = torch.empty((B, N, f_diag.numel()), dtype=y.dtype, device=y.device)
    zk = z0
    z[:, 0] = zk
    for k in range(N - 1):
        zk = (a if a.ndim == 1 else a[k]) * zk + gy0[:, k] + gy1[:, k]
        z[:, k + 1] = zk
    return z


class FilterBank(nn.Module):
    """``φ(z, y) = F z + G y`` of the filters (:func:`filter_bank`), as a module: the
    ``model.phi`` of a :class:`RegressionKKL` (its rollout steps the filters exactly,
    :func:`filter_outputs`, not by integrating this)."""

    def __init__(self, f_diag: Tensor, g: Tensor):
        super().__init__()
        self.register_buffer("f_diag", f_diag)
        self.register_buffer("g", g)
        self.nz, self.ny = int(g.shape[0]), int(g.shape[1])

    def forward(self, z: Tensor, y: Tensor) -> Tensor:
        return self.f_diag.to(z) * z + y @ self.g.to(z).transpose(0, 1)


class RegressionKKL(Observer):
    """``ż = F z + G y``, ``z_0 = T̂(x̂_0)``, ``x̂ = τ̂(z)`` (see the module docstring).

    Built by :func:`fit_regression_kkl`.  Every tensor of :meth:`simulate` follows the dtype
    and device of ``y``.

    Attributes
    ----------
    eigenvalues : ndarray ``(m,)``, the filter rates λ per output (``nz = ny·m``).
    T, tau : :class:`~kkl_casadi.kkl.maps.ScaledMLP`, the maps ``x → z`` and ``z → x``.
    model : the maps and ``phi`` (:class:`FilterBank`) as ``model.T``, ``model.tau``,
        ``model.phi``, the attributes a KKL observer's model has.
    fit : dict, what the fit reached: ``tau_rms`` / ``T_rms`` (RMS errors in the units of x
        and z on the held-out trajectories, on the training pairs when none is held out),
        ``n_samples``, ``n_traj_used``, ``burn``, ``train_seconds``.
    """

    name = "kkl_regress"
    nu = 0

    def __init__(self, eigenvalues: Any, nx: int, ny: int, T: nn.Module, tau: nn.Module, *,
                 name: str = "kkl_regress", fit: dict | None = None,
                 system: str | None = None, fingerprint: str | None = None,
                 meta: dict | None = None):
        self.eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
        self.nx, self.ny = int(nx), int(ny)
        #: what a run records beside the maps (preset, seed, the choice of the rates)
        self.meta = dict(meta or {})
        f_diag, g = filter_bank(self.eigenvalues, self.ny)
        self._f_diag, self._g = torch.from_numpy(f_diag), torch.from_numpy(g)
        self.nz = f_diag.size
        self.T, self.tau = T, tau
        #: ``model.T``, ``model.tau``, ``model.phi`` as a KKL observer's model has them
        self.model = nn.ModuleDict({"T": T, "tau": tau,
                                    "phi": FilterBank(self._f_diag, self._g)})
        self.name = name
        self.fit = dict(fit or {})
        self.system, self.fingerprint = system, fingerprint

    def save(self, path) -> Path:
        """Write the observer to ``path`` atomically (a kkl-casadi checkpoint, kind
        ``"kkl_regress"``); :func:`load_regression_kkl` reads it back."""
        meta = dict(self.meta)
        meta.update({"system": self.system, "fingerprint": self.fingerprint, "nx": self.nx,
                     "ny": self.ny, "eigenvalues": self.eigenvalues.tolist(), "name": self.name,
                     "fit": self.fit, "hidden": self.tau.hidden, "layers": self.tau.layers})
        return save_checkpoint(path, "kkl_regress", meta, {"T": self.T.state_dict(),
                                                           "tau": self.tau.state_dict()})

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the fitted maps."""
        return next(self.tau.parameters()).dtype

    def _maps_like(self, y: Tensor) -> tuple[nn.Module, nn.Module]:
        """``T̂``, ``τ̂`` in the dtype and device of ``y``: the maps themselves, or copies where
        they differ (so a float32 call does not round the fitted maps)."""
        p = next(self.tau.parameters())
        if (p.dtype, p.device) == (y.dtype, y.device):
            return self.T, self.tau
        return copy.deepcopy(self.T).to(y), copy.deepcopy(self.tau).to(y)

    def latent(self, y: Tensor, z0: Tensor, dt: float) -> Tensor:
        """The latent trajectory ``(B, N, nz)`` at the sample times of ``y`` from ``z0``
        ``(B, nz)`` at t_0."""
        return filter_outputs(y, self._f_diag.to(y), self._g.to(y), dt, z0)

    def simulate_latent(self, y: Tensor, z0: Tensor, dt: float) -> Tensor:
        """:meth:`latent` (the name a KKL observer's latent rollout has)."""
        return self.latent(y, z0, dt)

    def simulate(self, y: Tensor, xhat0: Tensor, dt: float, u: Tensor | None = None) -> Tensor:
        """Run the observer on ``y`` ``(B, N, ny)`` from ``xhat0``; return the estimates at
        the N sample times, ``(B, N, nx)``."""
        if u is not None:
            raise DataError(f"{self.name}.simulate: this observer has no input (its system "
                            "has nu = 0); call it without u=")
        self.check_inputs(y, xhat0, dt)
        T, tau = self._maps_like(y)
        with torch.no_grad():
            z = self.latent(y, T(xhat0), dt)
            return tau(z)


def load_regression_kkl(path, system: Any = None) -> RegressionKKL:
    """Read an observer written by :meth:`RegressionKKL.save` (``weights_only`` loading).

    With ``system``, the checkpoint must have been fitted on it (same fingerprint).

    Raises
    ------
    CheckpointError
        Missing, corrupt or foreign file, or one fitted on another system.
    """
    expect = {"fingerprint": system.fingerprint} if system is not None else None
    meta, state = load_checkpoint(path, "kkl_regress", expect)
    nx, ny, lam = meta["nx"], meta["ny"], np.asarray(meta["eigenvalues"])
    nz = ny * lam.size
    maps = {}
    with no_global_rng():
        for key, (n_in, n_out) in (("T", (nx, nz)), ("tau", (nz, nx))):
            sd = state[key]
            net = ScaledMLP(n_in, n_out, meta["hidden"], meta["layers"],
                            in_center=sd["in_center"], in_scale=sd["in_scale"],
                            dtype=sd["in_center"].dtype)
            net.load_state_dict(sd)
            net.requires_grad_(False)
            maps[key] = net
    own = ("system", "fingerprint", "nx", "ny", "eigenvalues", "name", "fit", "hidden",
           "layers")
    return RegressionKKL(lam, nx, ny, maps["T"], maps["tau"], name=meta["name"],
                         fit=meta["fit"], system=meta["system"],
                         fingerprint=meta["fingerprint"],
                         meta={k: v for k, v in meta.items() if k not in own})


def _simulate_training(system, n_traj: int, seed: int, dt: float, horizon: float):
    """Noise-free plant trajectories from uniform initial states in the init box, those that
    stay in the domain: ``x`` ``(n, K+1, nx)`` and ``y`` ``(n, K+1, ny)``."""
    from ..evaluation.plant import simulate_plant, _box
    lo, hi = _box(system, "init_box")
    gen = generator(seed, mult=_DATA_STREAM[0], offset=_DATA_STREAM[1])
    u01 = torch.rand((n_traj, lo.size), generator=gen, dtype=torch.float64)
    x0 = torch.from_numpy(lo) + torch.from_numpy(hi - lo) * u01
    traj = simulate_plant(system, x0, "N", dt=dt, horizon=horizon, seed=0, warn_left=False)
    ok = ~traj.left_domain
    if int(ok.sum()) < 2:
        raise DataError(f"{system.name}: only {int(ok.sum())} of {n_traj} training "
                        "trajectories stay in the domain; enlarge system.domain or shrink "
                        "its init_box")
    return traj.x[ok], traj.y[ok]


def fit_regression_kkl(system: Any, *, eigenvalues: Any = None, n_traj: int = 200,
                       horizon: float = 80.0, burn: float | None = None, dt: float = 0.01,
                       hidden: int = 64, layers: int = 3, iters: int = 12000,
                       batch: int = 2048, lr: float = 3e-3, heldout: float = 0.1,
                       seed: int = 0, progress: bool = True,
                       name: str = "kkl_regress", dtype: str = "float64") -> RegressionKKL:
    """Fit the KKL observer with fixed filters ``ż = F z + G y`` by regression.

    Parameters
    ----------
    system : SymbolicSystem without inputs (``nu = 0``)
    eigenvalues : sequence of positive rates λ, default :func:`default_eigenvalues`
        ``(2 nx + 1`` rates in ``[0.2, 2]``); the same bank filters every output.
    n_traj, horizon, burn, dt : the training data: ``n_traj`` noise-free trajectories from
        the init box, ``horizon`` s long with step ``dt``; the pairs with ``t ≥ burn`` are
        kept (``e^{-λ_min · burn}`` is what is left of the filters' zero start; default
        ``burn = 6 / λ_min``, which leaves e⁻⁶ of it).
    hidden, layers : the tanh MLPs of ``T̂`` and ``τ̂``.
    iters, batch, lr : Adam with a cosine schedule on both least-squares losses.
    heldout : share of the trajectories held out to report the fit (``fit["tau_rms"]``).
    seed : seed of the training data and of the networks; same seed → same observer.
    progress : tqdm bar.
    dtype : ``"float64"`` or ``"float32"``, the dtype of the maps and of their fit (the
        plant and the filters run in float64).

    Raises
    ------
    ConfigError
        Bad options (non-positive or repeated eigenvalues, ``burn ≥ horizon``, ...) or a
        system with known inputs.
    DataError
        Fewer than two training trajectories stay in the domain.
    """
    seed = check_seed(seed)
    if getattr(system, "nu", 0):
        raise ConfigError(f"{system.name} has known inputs (nu = {system.nu}); the regression "
                          "KKL is for autonomous systems (use kkl_opt_latent there)")
    nx, ny = int(system.nx), int(system.ny)
    lam = default_eigenvalues(nx) if eigenvalues is None else np.asarray(eigenvalues, float)
    filter_bank(lam, ny)   # refuses non-positive or repeated rates
    for key, val, least in (("n_traj", n_traj, 2), ("hidden", hidden, 1), ("layers", layers, 1),
                            ("iters", iters, 1), ("batch", batch, 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < least:
            raise ConfigError(f"{key} must be an integer >= {least}, got {val!r}")
    for key, val in (("horizon", horizon), ("dt", dt), ("lr", lr)):
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not (
                math.isfinite(val) and val > 0):
            raise ConfigError(f"{key} must be a positive finite number, got {val!r}")
    if burn is None:
        burn = 6.0 / float(np.min(lam))
    if isinstance(burn, bool) or not (isinstance(burn, (int, float)) and 0 <= burn < horizon):
        raise ConfigError(f"burn must lie in [0, horizon={horizon}) (default 6/λ_min; give a "
                          f"longer horizon or faster filters), got {burn!r}")
    if not (isinstance(heldout, (int, float)) and 0 <= heldout < 1):
        raise ConfigError(f"heldout must lie in [0, 1), got {heldout!r}")

    t_start = time.perf_counter()
    x, y = _simulate_training(system, int(n_traj), seed, dt, horizon)
    fitter = _Fit(x, y, lam, ny, dt, burn, heldout=heldout, hidden=hidden, layers=layers,
                  iters=iters, batch=batch, lr=lr, seed=seed, dtype=torch_dtype(dtype))
    log.info("%s: fitting T̂ and τ̂ on %d pairs from %d trajectories (λ = %s)", name,
             fitter.X.shape[0], fitter.n_used - fitter.n_out, np.array2string(lam, precision=3))
    fitter.run(int(iters), progress=progress, desc=f"{name} fit")
    obs = fitter.observer(system, name=name, n_traj=int(n_traj),
                          seconds=time.perf_counter() - t_start)
    log.info("%s: held-out RMS of τ̂ %.3g (x units), of T̂ %.3g (z units), %.0f s", name,
             obs.fit["tau_rms"], obs.fit["T_rms"], obs.fit["train_seconds"])
    return obs


class _Fit:
    """The least-squares fit of ``T̂`` and ``τ̂`` for one filter bank, step by step (so a run
    can stop every candidate bank after a few iterations and take the chosen one on).

    The pairs ``(x(t), z(t))`` with ``t ≥ burn`` of the noise-free trajectories ``x``, ``y``
    ``(n, K+1, ·)``; the first ``round(heldout · n)`` trajectories are held out.  Adam with a
    cosine schedule over ``iters`` on both losses, each in the data's scaled units.
    """

    def __init__(self, x, y, lam, ny, dt, burn, *, heldout, hidden, layers, iters, batch, lr,
                 seed, dtype: torch.dtype = torch.float64, stride: int = 1):
        nx = x.shape[-1]
        f_diag, g = filter_bank(lam, ny)
        self.lam, self.nx, self.ny, self.nz = np.asarray(lam, float), nx, ny, f_diag.size
        self.burn, self.seed, self.batch, self.iters = float(burn), int(seed), int(batch), 0
        z = filter_outputs(y, torch.from_numpy(f_diag), torch.from_numpy(g), dt,
                           torch.zeros(y.shape[0], f_diag.size, dtype=y.dtype))
        kb = int(round(burn / dt))
        self.n_used = x.shape[0]
        n_out = int(round(heldout * self.n_used)) if heldout > 0 else 0
        self.n_out = min(n_out, self.n_used - 1)

        def pairs(sl):      # every ``stride``-th sample from the burn on
            return (x[sl, kb::stride].reshape(-1, nx),
                    z[sl, kb::stride].reshape(-1, f_diag.size))

        # the pairs in the fit's dtype (the filters ran in float64)
        self.X, self.Z = (v.to(dtype) for v in pairs(slice(self.n_out, None)))
        self.Xh, self.Zh = ((v.to(dtype) for v in pairs(slice(0, self.n_out))) if self.n_out
                            else (self.X[:0], self.Z[:0]))
        X, Z = self.X, self.Z
        self.gen = generator(seed, mult=_NET_STREAM[0], offset=_NET_STREAM[1])
        # the data's scales (a coordinate constant over the data keeps the scale 1)
        self.sx, self.sz = (v.std(0).masked_fill(v.std(0) == 0, 1.0) for v in (X, Z))
        with no_global_rng():   # nn.Linear's own initialisation, overwritten from ``gen``
            self.T = ScaledMLP(nx, self.nz, hidden, layers, in_center=X.mean(0),
                               in_scale=self.sx, out_center=Z.mean(0), out_scale=self.sz,
                               generator=self.gen, dtype=X.dtype)
            self.tau = ScaledMLP(self.nz, nx, hidden, layers, in_center=Z.mean(0),
                                 in_scale=self.sz, out_center=X.mean(0), out_scale=self.sx,
                                 generator=self.gen, dtype=X.dtype)
        self.opt = torch.optim.Adam(list(self.T.parameters()) + list(self.tau.parameters()),
                                    lr=lr)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingLR(self.opt, int(iters))

    def run(self, n: int, *, progress: bool = False, desc: str = "kkl_regress fit") -> None:
        """``n`` more Adam iterations."""
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=int(n), desc=desc, leave=False)
        X, Z, sx, sz = self.X, self.Z, self.sx, self.sz
        for _ in range(int(n)):
            idx = torch.randint(0, X.shape[0], (self.batch,), generator=self.gen)
            xb, zb = X[idx], Z[idx]
            # the two least-squares losses, each in the data's scaled units
            loss = (((self.tau(zb) - xb) / sx) ** 2).mean() + \
                (((self.T(xb) - zb) / sz) ** 2).mean()
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            self.sched.step()
            self.iters += 1
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()

    def state(self) -> dict:
        """What :meth:`load_state` needs to go on from here (for a checkpoint)."""
        return {"T": self.T.state_dict(), "tau": self.tau.state_dict(),
                "opt": self.opt.state_dict(), "sched": self.sched.state_dict(),
                "gen": self.gen.get_state(), "iters": self.iters}

    def load_state(self, st: dict) -> None:
        self.T.load_state_dict(st["T"])
        self.tau.load_state_dict(st["tau"])
        self.opt.load_state_dict(st["opt"])
        self.sched.load_state_dict(st["sched"])
        self.gen.set_state(st["gen"])
        self.iters = int(st["iters"])

    def observer(self, system, *, name: str = "kkl_regress", n_traj: int | None = None,
                 seconds: float = 0.0, frozen: bool = True) -> RegressionKKL:
        """The observer of the maps as they are now (copies with ``frozen=False``, so that the
        fit can go on)."""
        with torch.no_grad():
            Xr, Zr = (self.Xh, self.Zh) if self.n_out else (self.X, self.Z)
            tau_rms = float(((self.tau(Zr) - Xr) ** 2).sum(-1).mean().sqrt())
            T_rms = float(((self.T(Xr) - Zr) ** 2).sum(-1).mean().sqrt())
        fit = {"tau_rms": tau_rms, "T_rms": T_rms, "heldout_traj": self.n_out,
               "n_samples": int(self.X.shape[0]), "n_traj_used": int(self.n_used),
               "n_traj": int(self.n_used if n_traj is None else n_traj),
               "eigenvalues": self.lam.tolist(), "burn": self.burn, "seed": self.seed,
               "iters": self.iters, "train_seconds": float(seconds)}
        T, tau = (self.T, self.tau) if frozen else (copy.deepcopy(self.T),
                                                    copy.deepcopy(self.tau))
        for p in list(T.parameters()) + list(tau.parameters()):
            p.requires_grad_(False)
        return RegressionKKL(self.lam, self.nx, self.ny, T, tau, name=name, fit=fit,
                             system=system.name,
                             fingerprint=getattr(system, "fingerprint", None))


# --------------------------------------------------------------------------------------------
# kkl_regress in a run: the rates chosen on validation trajectories, then the maps fitted

#: the files of ``kkl_regress`` in a run's ``stage2/`` folder
CHECKPOINT = "observer_kkl_regress.pt"
METRICS = "stage2_kkl_regress.json"
#: the candidate banks after their first iterations (removed once the observer is written)
SCREEN_DIR = "kkl_regress_screen"
#: the rule of the choice, as metrics.json and the report state it
RATE_RULE = ("λ_min = s·ω for each s of rate_scales (ω the output's measured rate), 2nx+1 "
             "rates in [λ_min, rate_ratio·λ_min]; each bank fitted screen_iters iterations, "
             "the lowest Test-M RMSE on validation trajectories of their own seed kept and "
             "fitted on to iters")


def output_rate(y: Tensor, dt: float) -> float:
    """The output's rate ``ω`` (1/s) along noise-free trajectories ``y`` ``(B, N, ny)``.

    .. math::

        ω_j = \\operatorname{median}_b
              \\frac{\\operatorname{RMS}_k \\dot y_{j}}{\\operatorname{RMS}_k (y_j - \\bar y_j)},
        \\qquad ω = \\Big(\\prod_j ω_j\\Big)^{1/n_y},

    ``ẏ`` from the differences of the samples, ``ȳ`` the trajectory's mean: for a sine of
    angular frequency ``w`` it is ``w``, for a decay ``e^{−at}`` about ``a``.  A trajectory
    along which an output is constant is left out of that output's median;
    :class:`~kkl_casadi.errors.DataError` if it is constant along all of them.
    """
    y = y.to(torch.float64)
    dy = (y[:, 1:] - y[:, :-1]) / float(dt)
    num = dy.pow(2).mean(1).sqrt()
    den = (y - y.mean(1, keepdim=True)).pow(2).mean(1).sqrt()
    rates = []
    for j in range(y.shape[-1]):
        ok = den[:, j] > 1e-12 * (1.0 + y[:, :, j].abs().max())
        if not bool(ok.any()):
            raise DataError(f"output {j + 1} does not move along any of the trajectories "
                            "from the init box: the regression KKL has nothing to filter "
                            "(check h and init_box)")
        rates.append(float((num[ok, j] / den[ok, j]).median()))
    return float(np.exp(np.mean(np.log(rates))))


def candidate_banks(nx: int, omega: float, scales, ratio: float) -> list[np.ndarray]:
    """The candidate filter rates: per scale ``s``, ``2 nx + 1`` rates spaced geometrically in
    ``[s ω, ratio · s ω]``."""
    return [default_eigenvalues(nx, s * omega, ratio * s * omega) for s in scales]


def train_regression_kkl(system: Any, *, preset: str = "quick", seed: int = 0, out=None,
                         options: dict | None = None, evaluation: dict | None = None,
                         progress: bool = True) -> tuple[RegressionKKL, dict]:
    """The ``kkl_regress`` observer of a run, its filter rates chosen by the run itself.

    1. ``ω`` = :func:`output_rate` on noise-free trajectories from the init box;
    2. one candidate bank per ``rate_scales`` entry ``s`` (:func:`candidate_banks`), each
       fitted as :func:`fit_regression_kkl` does (the same training trajectories, each bank
       dropping its first ``6/λ_min`` seconds) for ``screen_iters`` iterations;
    3. the bank of lowest Test-M RMSE on ``val_traj`` validation trajectories (a seed of their
       own, :func:`~kkl_casadi.evaluation.plant.validation_seed` with the label
       ``"kkl_regress rates"``; never the test's, nor the trajectories the run chooses its
       variant on) goes on to ``iters`` iterations on the same schedule.

    Parameters
    ----------
    system : SymbolicSystem without known inputs
    preset : {"smoke", "quick", "paper"}, the options of :mod:`kkl_casadi.options.regress`
    seed : the run seed: training data, networks and validation trajectories derive from it
    out : path-like, optional
        The run's ``stage2/`` folder: ``observer_kkl_regress.pt`` and
        ``stage2_kkl_regress.json`` are written there (atomically); an observer already there
        for this system, preset, seed and options is loaded instead of fitted, and the
        candidate banks resume after their screening.
    options : dict, optional
        Overrides of the preset (:func:`~kkl_casadi.options.regress.resolve_regress_options`).
    evaluation : dict, optional
        Protocol fields of the validation (``horizon``, ``t_window``; default the plant's
        protocol).
    progress : tqdm bars.

    Returns
    -------
    (RegressionKKL, dict) : the observer and its metrics (what ``stage2_kkl_regress.json``
    holds: ``omega``, ``candidates`` with their validation RMSE, ``chosen``, ``fit``, ...).

    Raises
    ------
    ConfigError
        A system with known inputs, bad options, or a checkpoint in ``out`` fitted with other
        options.
    DataError
        The plant gives nothing to fit: an output that does not move along the trajectories
        from the init box, or fewer than two training trajectories that stay in the domain
        (a run then records why in ``metrics.json["stage2"]["not_trained"]``).
    """
    from ..evaluation.metrics import evaluate_observers
    from ..evaluation.plant import validation_seed
    from ..options.protocol import Protocol
    from ..options import REGRESS, resolve_regress_options
    from ..storage import atomic_write_json, checkpoint_meta

    seed = check_seed(seed)
    if getattr(system, "nu", 0):
        raise ConfigError(f"{system.name} has known inputs (nu = {system.nu}); kkl_regress "
                          "is for autonomous systems only: choose another variant (the "
                          "stage-2 variants take known inputs)")
    cfg = resolve_regress_options(preset, options)
    out = Path(out) if out is not None else None
    record = {"fingerprint": system.fingerprint, "preset": preset, "seed": seed,
              "config": cfg}
    screen = out / SCREEN_DIR if out is not None else None
    if out is not None and (out / CHECKPOINT).is_file():
        meta = checkpoint_meta(out / CHECKPOINT, "kkl_regress")
        differs = [k for k, v in record.items() if meta.get(k) != _plain(v)]
        if differs:
            raise ConfigError(f"{out / CHECKPOINT} was fitted with another "
                              f"{', '.join(differs)}; delete it to fit kkl_regress again")
        obs = load_regression_kkl(out / CHECKPOINT, system)
        log.info("%s: loaded from %s", REGRESS, out / CHECKPOINT)
        _remove_screen(screen)     # left by a process stopped right after the save
        try:
            metrics = json.loads((out / METRICS).read_text())
        except (OSError, ValueError):
            metrics = None
        if not isinstance(metrics, dict) or "candidates" not in metrics:
            # lost, or a "not_trained" record of an earlier attempt: the checkpoint's copy
            metrics = dict(obs.meta.get("metrics", {}))
            atomic_write_json(out / METRICS, metrics)
        return obs, metrics

    t_start = time.perf_counter()
    protocol = Protocol.from_dict(getattr(system, "protocol", None) or {})
    dt = float(protocol.dt)
    nx, ny = int(system.nx), int(system.ny)
    # the output's rate on short trajectories: their second half, past the initial transient,
    # or the whole of them where the output has come to rest by then
    _, y_probe = _simulate_training(system, 20, seed, dt, float(protocol.horizon))
    try:
        omega = output_rate(y_probe[:, y_probe.shape[1] // 2:], dt)
    except DataError:
        omega = output_rate(y_probe, dt)
    banks = candidate_banks(nx, omega, cfg["rate_scales"], cfg["rate_ratio"])
    burns = [6.0 / float(lam[0]) for lam in banks]
    horizon = dt * math.ceil((max(burns) + cfg["span"] / omega) / dt)   # whole steps
    x, y = _simulate_training(system, cfg["n_traj"], seed, dt, horizon)
    log.info("%s: output rate ω = %.3g /s; candidate banks λ_min = %s; %d training "
             "trajectories of %.0f s", REGRESS, omega,
             ", ".join(f"{lam[0]:.3g}" for lam in banks), x.shape[0], horizon)
    # a slow plant keeps about 100 pairs per 1/ω (every sample where ω dt ≥ 0.01)
    stride = max(1, int(1.0 / (100.0 * omega * dt)))
    fits = [_Fit(x, y, lam, ny, dt, burn, heldout=cfg["heldout"], hidden=cfg["hidden"],
                 layers=cfg["layers"], iters=cfg["iters"], batch=cfg["batch"], lr=cfg["lr"],
                 seed=seed, dtype=torch_dtype(cfg["dtype"]), stride=stride)
            for lam, burn in zip(banks, burns)]
    del x, y
    for i, fit in enumerate(fits):
        path = screen / f"bank{i}.pt" if screen is not None else None
        if path is not None and path.is_file():
            try:
                _, st = load_checkpoint(path, "kkl_regress_screen",
                                           {**record, "eigenvalues": banks[i].tolist()})
                fit.load_state(st)
                log.info("%s: bank %d (λ_min = %.3g) resumed after its screening", REGRESS,
                         i, banks[i][0])
                continue
            except KKLError as exc:
                log.warning("%s: %s; fitting that bank again", REGRESS, exc)
        fit.run(cfg["screen_iters"], progress=progress,
                desc=f"{REGRESS} bank {i + 1}/{len(fits)}")
        if path is not None:
            save_checkpoint(path, "kkl_regress_screen",
                            {**record, "eigenvalues": banks[i].tolist()}, fit.state())
    # the choice, on validation trajectories of their own seed
    vseed = validation_seed(seed, "kkl_regress rates")
    cands = {f"bank{i}": fit.observer(system, frozen=False) for i, fit in enumerate(fits)}
    ev = evaluate_observers(system, cands, test="M", seed=vseed, n_traj=cfg["val_traj"],
                            keep_trajectories=False, n_boot=1, progress=False,
                            **(evaluation or {}))
    rmse = [ev.block["M"][f"bank{i}"]["rmse"] for i in range(len(fits))]
    finite = [i for i, v in enumerate(rmse) if v is not None and math.isfinite(v)]
    if finite:
        chosen = min(finite, key=lambda i: (rmse[i], i))
    else:
        chosen = min(range(len(fits)), key=lambda i: (cands[f"bank{i}"].fit["tau_rms"], i))
        log.warning("%s: every candidate bank diverged on the validation trajectories; kept "
                    "the one of lowest held-out τ̂ error", REGRESS)
    candidates = [{"scale": s, "lam_min": float(lam[0]), "lam_max": float(lam[-1]),
                   "eigenvalues": lam.tolist(), "burn": b, "val_rmse": rmse[i],
                   "tau_rms_screen": cands[f"bank{i}"].fit["tau_rms"]}
                  for i, (s, lam, b) in enumerate(zip(cfg["rate_scales"], banks, burns))]
    log.info("%s: validation Test-M RMSE %s: bank λ_min = %.3g kept", REGRESS,
             ", ".join(f"{c['lam_min']:.3g}: {c['val_rmse']:.4g}" for c in candidates),
             banks[chosen][0])
    cands = None
    best = fits[chosen]
    fits = None
    best.run(cfg["iters"] - best.iters, progress=progress, desc=f"{REGRESS} fit")
    seconds = time.perf_counter() - t_start
    obs = best.observer(system, n_traj=cfg["n_traj"], seconds=seconds)
    metrics = {"variant": REGRESS, "preset": preset, "seed": seed, "omega": omega,
               "rule": RATE_RULE, "validation_seed": vseed, "val_traj": cfg["val_traj"],
               "candidates": candidates, "chosen": chosen,
               "eigenvalues": obs.eigenvalues.tolist(), "fit": obs.fit,
               "train_seconds": seconds, "config": cfg}
    obs.meta = {**_plain(record), "variant": REGRESS, "done": True, "metrics": metrics}
    log.info("%s: fitted in %.0f s (held-out RMS of τ̂ %.3g)", REGRESS, seconds,
             obs.fit["tau_rms"])
    if out is not None:
        obs.save(out / CHECKPOINT)
        atomic_write_json(out / METRICS, metrics)
        _remove_screen(screen)
    return obs, metrics


def _remove_screen(screen: Path | None) -> None:
    """The screened banks' checkpoints, once the observer is written."""
    if screen is not None and screen.is_dir():
        for p in screen.glob("bank*.pt"):
            p.unlink(missing_ok=True)
        remove_empty_dirs(screen)


def _plain(v):
    """``v`` as its JSON round trip (how a checkpoint's metadata compares)."""
    return json.loads(json.dumps(v))
