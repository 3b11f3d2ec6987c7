"""Training points: uniform in a box, or along a plant's own trajectories.

Both stages fit their maps on samples of the domain X (eq:dataset).  A plant that lives on an
attractor fills little of a box that holds its trajectories, so a share of the samples can
be taken where the trajectories go (the ``traj_fraction`` option of both stages).
"""

from __future__ import annotations

import numpy as np
import torch

from .integrate import rollout

Tensor = torch.Tensor


def uniform_points(n: int, box, gen: torch.Generator, dtype=torch.float64) -> Tensor:
    """``n`` points uniform in the box ``(lower, upper)``, drawn in float64 from ``gen``."""
    lo = torch.as_tensor(np.asarray(box[0], float), dtype=torch.float64)
    hi = torch.as_tensor(np.asarray(box[1], float), dtype=torch.float64)
    u = torch.rand(n, lo.numel(), generator=gen, dtype=torch.float64)
    return (lo + (hi - lo) * u).to(dtype)


def trajectory_points(system, n: int, horizon: float, gen: torch.Generator, *,
                      dt: float = 0.01, per_traj: int = 50) -> Tensor:
    """``n`` states visited by noise-free trajectories of ``system`` (float64, CPU).

    ``ceil(n / per_traj)`` initial states uniform in ``system.init_box`` are integrated with
    RK4 (step ``dt``) over ``[0, horizon]``; each trajectory gives ``per_traj`` states at
    times drawn uniformly from its grid.  States outside ``system.domain`` (or non-finite) are
    replaced by uniform samples of the domain, so every point stays where the maps are
    defined.
    """
    n_traj = -(-n // per_traj)
    lo, hi = (torch.as_tensor(np.asarray(b, float), dtype=torch.float64)
              for b in system.init_box)
    x0 = lo + (hi - lo) * torch.rand(n_traj, system.nx, generator=gen, dtype=torch.float64)
    f = system.to_torch().f
    n_steps = max(1, int(round(horizon / dt)))
    with torch.no_grad():
        xs = rollout(lambda x, _u: f(x), x0, x0.new_zeros(n_traj, n_steps, 0), dt)
    k = torch.randint(0, n_steps + 1, (n_traj, per_traj), generator=gen)
    pts = torch.gather(xs, 1, k.unsqueeze(-1).expand(-1, -1, system.nx)).reshape(-1, system.nx)
    pts = pts[:n]
    dlo, dhi = (torch.as_tensor(np.asarray(b, float), dtype=torch.float64)
                for b in system.domain)
    out = ~(torch.isfinite(pts).all(-1) & (pts >= dlo).all(-1) & (pts <= dhi).all(-1))
    if out.any():
        pts[out] = uniform_points(int(out.sum()), system.domain, gen)
    return pts


def replace_by_trajectories(system, xs: Tensor, fraction: float, horizon: float,
                            gen: torch.Generator) -> Tensor:
    """Overwrite the first ``round(fraction · len(xs))`` rows of ``xs`` (in place) with
    :func:`trajectory_points`; nothing is drawn when that count is 0."""
    m = int(round(float(fraction) * xs.shape[0]))
    if m:
        xs[:m] = trajectory_points(system, m, horizon, gen).to(xs)
    return xs
