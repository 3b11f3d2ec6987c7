"""Stage-2 trajectory consistency (multiple shooting) along simulated plant trajectories.

The latent error of a KKL observer obeys ``ė = φ̂(z, y) − φ̂(T̂(x), y) − r_pde(x(t))``, so
``e(t) = −∫ Φ(t, s) r_pde(x(s)) ds``: a PDE residual that is small at every sample but of one
sign along an orbit accumulates, and eq:loss_L, a mean over points, cannot see it.  The
trajectory-consistency loss looks along the orbits themselves.  On windows
``[t_i, t_i + H]`` of noise-free trajectories of the plant, each started on the learned
manifold, ``z_i(t_i) = T̂(x(t_i))``, and integrated with the simulated ``y`` by the deployed
observer's own causal scheme (:func:`kkl_casadi.integrate.rollout_sampled`),

.. math::

    ℓ_{traj} = \\frac{1}{|W|} \\sum_{i, j} \\Big( w_{traj}\\, |τ̂(z_i(t_j)) − x(t_j)|^2
               + w_{traj,lat}\\, |z_i(t_j) − T̂(x(t_j))|^2 \\Big),

the mean over the samples ``t_j ∈ (t_i, t_i + H]`` of every window (both terms in the units
of ℓ_inv and ℓ_pde).  It is minimised beside eq:loss_L (ℓ_opt keeps the local gain) in a
phase of ``shoot_iters`` Adam iterations after the Levenberg–Marquardt polish (:mod:`.run`);
the gradient runs through the rollout.  Options: :mod:`kkl_casadi.options.stage2`.
"""

from __future__ import annotations

import logging
import zlib
from typing import NamedTuple

import numpy as np
import torch

from ..errors import DataError
from ..evaluation.inputs import default_signal
from ..evaluation.plant import _box, simulate_plant
from ..options.protocol import Protocol
from .model import latent_rollout

Tensor = torch.Tensor
log = logging.getLogger(__name__)

__all__ = ["ShootingData", "shooting_data", "shooting_losses", "shooting_windows"]



def _stream(seed: int, label: bytes, k: int = 0) -> torch.Generator:
    """A generator of its own for ``(seed, label, k)`` (a hash of all three, so that no seed's
    shooting stream is another stream of the training, or of another seed)."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(label), int(k)])
    return torch.Generator().manual_seed(int(ss.generate_state(1, dtype=np.uint64)[0] >> 1))


class ShootingData(NamedTuple):
    """Noise-free trajectories of the plant at its protocol's sample times.

    Attributes
    ----------
    x : Tensor ``(B, K + 1, nx)``, the states
    y : Tensor ``(B, K + 1, ny)``, the measurements ``h(x_k)`` (``h(x_k, u_k)``)
    u : Tensor ``(B, K + 1, nu)`` or None, the known input
    dt : float, the sample period
    steps : int, the samples of a window after its first (``round(H / dt)``)
    """

    x: Tensor
    y: Tensor
    u: Tensor | None
    dt: float
    steps: int


def _protocol(system) -> Protocol:
    return Protocol.from_dict(getattr(system, "protocol", None) or {})


def shooting_data(system, cfg, seed: int, *, validation: bool = False,
                  dtype: torch.dtype = torch.float64, device=None) -> ShootingData:
    """``cfg["shoot_traj"]`` trajectories over ``cfg["traj_horizon"]`` seconds from initial
    states uniform in the init box (a stream of their own, derived from ``seed``), simulated
    noise-free by the evaluation's plant simulator at the plant's protocol ``dt`` (its
    substeps); a system with inputs is driven by its test signal (:func:`default_signal`),
    drawn from the same stream.  Trajectories that leave the domain are dropped.

    Raises
    ------
    DataError
        Every trajectory left the domain, or a window is longer than the trajectories.
    """
    p = _protocol(system)
    dt = float(p.dt)
    n_steps = max(1, int(round(float(cfg["traj_horizon"]) / dt)))
    steps = int(round(float(cfg["shoot_window"]) / dt))
    if steps < 1:
        raise DataError(f"shoot_window ({cfg['shoot_window']} s) is shorter than the plant's "
                        f"sample period ({dt} s); give at least one period")
    if steps >= n_steps:
        raise DataError(f"shoot_window ({cfg['shoot_window']} s) is not shorter than the "
                        f"trajectories (traj_horizon {cfg['traj_horizon']} s); shorten it")
    n = int(cfg["shoot_traj"])
    gen = _stream(seed, b"shooting validation trajectories" if validation
                  else b"shooting trajectories")
    lo, hi = (torch.from_numpy(b) for b in _box(system, "init_box"))
    x0 = lo + (hi - lo) * torch.rand(n, system.nx, generator=gen, dtype=torch.float64)
    u = None
    if getattr(system, "nu", 0):
        u_seed = int(torch.randint(0, 2 ** 62, (1,), generator=gen))
        u = default_signal(system).sample(system, n, n_steps + 1, dt, seed=u_seed,
                                          dtype=torch.float64)
    with torch.no_grad():
        plant = simulate_plant(system, x0, "N", dt=dt, n_steps=n_steps, generator=gen,
                               u=u, substeps=p.plant_substeps, warn_left=False)
    keep = ~plant.left_domain
    if not keep.any():
        raise DataError(f"every one of the {n} shooting trajectories left the domain of "
                        f"{system.name!r}; shorten traj_horizon or widen the domain")

    if not keep.all():
        log.info("stage 2: %d of %d %s trajectories for the trajectory-consistency loss left "
                 "the domain and are not used", int((~keep).sum()), n,
                 "validation" if validation else "training")

    def cast(v):
        return None if v is None else v[keep].to(dtype=dtype, device=device)

    return ShootingData(cast(plant.x), cast(plant.y), cast(u), dt, steps)


def shooting_windows(data: ShootingData, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor]:
    """``n`` windows drawn from ``gen``: the trajectory of each and its first sample,
    uniform over the windows that fit the trajectories."""
    B, K1 = data.x.shape[:2]
    traj = torch.randint(0, B, (n,), generator=gen)
    start = torch.randint(0, K1 - data.steps, (n,), generator=gen)
    return traj, start


def shooting_losses(model, data: ShootingData, traj: Tensor, start: Tensor) -> dict[str, Tensor]:
    """The two means of ℓ_traj on the windows ``(traj, start)`` (:func:`shooting_windows`):
    ``l_traj`` (``|τ̂(z) − x|²``) and ``l_traj_latent`` (``|z − T̂(x)|²``), each summed
    over its coordinates and averaged over the samples after each window's first."""
    dev = data.x.device
    idx = start.to(dev)[:, None] + torch.arange(data.steps + 1, device=dev)
    rows = traj.to(dev)[:, None]
    xw, yw = data.x[rows, idx], data.y[rows, idx]
    uw = None if data.u is None else data.u[rows, idx]
    z0 = model.T(xw[:, 0])
    z = latent_rollout(model, yw, uw, z0, data.dt, implicit_grad=True)[:, 1:]
    xt = xw[:, 1:]
    return {"l_traj": ((model.tau(z) - xt) ** 2).sum(-1).mean(),
            "l_traj_latent": ((z - model.T(xt)) ** 2).sum(-1).mean()}


def traj_objective(cfg, losses) -> Tensor | float:
    """``w_traj l_traj + w_traj_latent l_traj_latent`` of :func:`shooting_losses`' means."""
    return cfg["w_traj"] * losses["l_traj"] + cfg["w_traj_latent"] * losses["l_traj_latent"]


def validation_windows(data: ShootingData, n: int, seed: int) -> tuple[Tensor, Tensor]:
    """A fixed set of ``n`` windows of validation trajectories (for the logged ℓ_traj)."""
    return shooting_windows(data, n, _stream(seed, b"shooting validation windows"))


def window_generator(seed: int, k: int) -> torch.Generator:
    """The stream of shooting iteration ``k`` (windows and ball samples): (seed, k) alone, so a
    resumed phase repeats an uninterrupted one."""
    return _stream(seed, b"shooting windows", k)
