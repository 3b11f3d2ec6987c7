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
errors (faster filters: smaller regression error, more noise), which is the choice
``benchmarks/bench_regress.py`` makes on validation trajectories.

Public API: :func:`fit_regression_kkl`, the observer :class:`RegressionKKL` (``save``) and
:func:`load_regression_kkl`.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError
from ..observer import Observer, sample_steps
from ..seeding import check_seed, generator, no_global_rng
from ..storage import load_checkpoint, save_checkpoint
from .maps import ScaledMLP

Tensor = torch.Tensor
log = logging.getLogger(__name__)

__all__ = ["RegressionKKL", "default_eigenvalues", "filter_bank", "filter_outputs",
           "fit_regression_kkl", "load_regression_kkl"]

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


class RegressionKKL(Observer):
    """``ż = F z + G y``, ``z_0 = T̂(x̂_0)``, ``x̂ = τ̂(z)`` (see the module docstring).

    Built by :func:`fit_regression_kkl`.  Every tensor of :meth:`simulate` follows the dtype
    and device of ``y``.

    Attributes
    ----------
    eigenvalues : ndarray ``(m,)``, the filter rates λ per output (``nz = ny·m``).
    T, tau : :class:`~kkl_casadi.kkl.maps.ScaledMLP`, the maps ``x → z`` and ``z → x``.
    fit : dict, what the fit reached: ``tau_rms`` / ``T_rms`` (RMS errors in the units of x
        and z on the held-out trajectories, on the training pairs when none is held out),
        ``n_samples``, ``n_traj_used``, ``burn``, ``train_seconds``.
    """

    name = "kkl_regress"

    def __init__(self, eigenvalues: Any, nx: int, ny: int, T: nn.Module, tau: nn.Module, *,
                 name: str = "kkl_regress", fit: dict | None = None,
                 system: str | None = None, fingerprint: str | None = None):
        self.eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
        self.nx, self.ny = int(nx), int(ny)
        f_diag, g = filter_bank(self.eigenvalues, self.ny)
        self._f_diag, self._g = torch.from_numpy(f_diag), torch.from_numpy(g)
        self.nz = f_diag.size
        self.T, self.tau = T, tau
        self.name = name
        self.fit = dict(fit or {})
        self.system, self.fingerprint = system, fingerprint

    def save(self, path) -> Path:
        """Write the observer to ``path`` atomically (a kkl-casadi checkpoint, kind
        ``"kkl_regress"``); :func:`load_regression_kkl` reads it back."""
        meta = {"system": self.system, "fingerprint": self.fingerprint, "nx": self.nx,
                "ny": self.ny, "eigenvalues": self.eigenvalues.tolist(), "name": self.name,
                "fit": self.fit, "hidden": self.tau.hidden, "layers": self.tau.layers}
        return save_checkpoint(path, "kkl_regress", meta, {"T": self.T.state_dict(),
                                                           "tau": self.tau.state_dict()})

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
    return RegressionKKL(lam, nx, ny, maps["T"], maps["tau"], name=meta["name"],
                         fit=meta["fit"], system=meta["system"],
                         fingerprint=meta["fingerprint"])


def _simulate_training(system, n_traj: int, seed: int, dt: float, horizon: float):
    """Noise-free plant trajectories from uniform initial states in the init box, those that
    stay in the domain: ``x`` ``(n, K+1, nx)`` and ``y`` ``(n, K+1, ny)``."""
    from ..evaluation.plant import simulate_plant, _box
    lo, hi = _box(system, "init_box")
    gen = generator(seed, mult=_DATA_STREAM[0], offset=_DATA_STREAM[1])
    u01 = torch.rand((n_traj, lo.size), generator=gen, dtype=torch.float64)
    x0 = torch.from_numpy(lo) + torch.from_numpy(hi - lo) * u01
    traj = simulate_plant(system, x0, "N", dt=dt, horizon=horizon, seed=0)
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
                       name: str = "kkl_regress") -> RegressionKKL:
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
    f_diag, g = filter_bank(lam, ny)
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
    f_t, g_t = torch.from_numpy(f_diag), torch.from_numpy(g)
    z = filter_outputs(y, f_t, g_t, dt, torch.zeros(y.shape[0], f_diag.size,
                                                     dtype=y.dtype))
    kb = int(round(burn / dt))
    n_used = x.shape[0]
    n_out = int(round(heldout * n_used)) if heldout > 0 else 0
    n_out = min(n_out, n_used - 1)

    def pairs(sl):
        return x[sl, kb:].reshape(-1, nx), z[sl, kb:].reshape(-1, f_diag.size)

    X, Z = pairs(slice(n_out, None))
    Xh, Zh = pairs(slice(0, n_out)) if n_out else (X[:0], Z[:0])
    gen = generator(seed, mult=_NET_STREAM[0], offset=_NET_STREAM[1])
    dtype = X.dtype
    # the data's scales (a coordinate constant over the data keeps the scale 1)
    sx, sz = (v.std(0).masked_fill(v.std(0) == 0, 1.0) for v in (X, Z))
    with no_global_rng():   # nn.Linear's own initialisation, overwritten from ``gen``
        T = ScaledMLP(nx, f_diag.size, hidden, layers, in_center=X.mean(0), in_scale=sx,
                      out_center=Z.mean(0), out_scale=sz, generator=gen, dtype=dtype)
        tau = ScaledMLP(f_diag.size, nx, hidden, layers, in_center=Z.mean(0), in_scale=sz,
                        out_center=X.mean(0), out_scale=sx, generator=gen, dtype=dtype)
    params = list(T.parameters()) + list(tau.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, int(iters))
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=int(iters), desc=f"{name} fit", leave=False)
    log.info("%s: fitting T̂ and τ̂ on %d pairs from %d trajectories (λ = %s)", name,
             X.shape[0], n_used - n_out, np.array2string(lam, precision=3))
    for _ in range(int(iters)):
        idx = torch.randint(0, X.shape[0], (int(batch),), generator=gen)
        xb, zb = X[idx], Z[idx]
        # the two least-squares losses, each in the data's scaled units
        loss = (((tau(zb) - xb) / sx) ** 2).mean() + (((T(xb) - zb) / sz) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    with torch.no_grad():
        Xr, Zr = (Xh, Zh) if n_out else (X, Z)
        tau_rms = float(((tau(Zr) - Xr) ** 2).sum(-1).mean().sqrt())
        T_rms = float(((T(Xr) - Zr) ** 2).sum(-1).mean().sqrt())
    fit = {"tau_rms": tau_rms, "T_rms": T_rms, "heldout_traj": n_out,
           "n_samples": int(X.shape[0]), "n_traj_used": int(n_used), "n_traj": int(n_traj),
           "eigenvalues": lam.tolist(), "burn": float(burn), "seed": seed,
           "train_seconds": time.perf_counter() - t_start}
    log.info("%s: held-out RMS of τ̂ %.3g (x units), of T̂ %.3g (z units), %.0f s", name,
             tau_rms, T_rms, fit["train_seconds"])
    for p in params:
        p.requires_grad_(False)
    return RegressionKKL(lam, nx, ny, T, tau, name=name, fit=fit, system=system.name,
                         fingerprint=getattr(system, "fingerprint", None))
