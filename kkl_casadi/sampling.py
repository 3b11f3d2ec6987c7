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
                      dt: float = 0.01, per_traj: int = 50, speed_share: float = 0.0) -> Tensor:
    """``n`` states visited by noise-free trajectories of ``system`` (float64, CPU).

    ``ceil(n / per_traj)`` initial states uniform in ``system.init_box`` are integrated with
    RK4 (step ``dt``) over ``[0, horizon]``; each trajectory gives ``per_traj`` states at
    times drawn from its grid: the last ``round(speed_share · per_traj)`` of them uniformly in
    arc length, the others uniformly in time.  Arc length is measured in the state scaled by
    the domain's half-widths r, ``ds = |r⁻¹ f(x)| dt``: it puts samples where the state moves
    fast (a plant whose orbits spend little time in fast excursions, such as Rössler's spikes
    in x₃, would otherwise get few samples there).  States outside ``system.domain`` (or
    non-finite) are replaced by uniform samples of the domain, so every point stays where the
    maps are defined.
    """
    n_traj = -(-n // per_traj)
    lo, hi = (torch.as_tensor(np.asarray(b, float), dtype=torch.float64)
              for b in system.init_box)
    x0 = lo + (hi - lo) * torch.rand(n_traj, system.nx, generator=gen, dtype=torch.float64)
    f = system.to_torch().f
    n_steps = max(1, int(round(horizon / dt)))
    with torch.no_grad():
        xs = rollout(lambda x, _u: f(x), x0, x0.new_zeros(n_traj, n_steps, 0), dt)
    dlo, dhi = (torch.as_tensor(np.asarray(b, float), dtype=torch.float64)
                for b in system.domain)
    n_speed = int(round(float(speed_share) * per_traj))
    k = torch.randint(0, n_steps + 1, (n_traj, per_traj - n_speed), generator=gen)
    if n_speed:
        speed = (f(xs.reshape(-1, system.nx)) / (0.5 * (dhi - dlo))).norm(dim=-1)
        speed = torch.nan_to_num(speed.reshape(n_traj, n_steps + 1), nan=0.0, posinf=0.0)
        w = speed + 1e-12 * speed.amax(1, keepdim=True)
        w[w.sum(1) == 0] = 1.0  # a trajectory at rest: uniform in time
        k = torch.cat([k, torch.multinomial(w, n_speed, replacement=True, generator=gen)], 1)
    pts = torch.gather(xs, 1, k.unsqueeze(-1).expand(-1, -1, system.nx)).reshape(-1, system.nx)
    pts = pts[:n]
    out = ~(torch.isfinite(pts).all(-1) & (pts >= dlo).all(-1) & (pts <= dhi).all(-1))
    if out.any():
        pts[out] = uniform_points(int(out.sum()), system.domain, gen)
    return pts


def replace_by_trajectories(system, xs: Tensor, fraction: float, horizon: float,
                            gen: torch.Generator, speed_share: float = 0.0) -> Tensor:
    """Overwrite the first ``round(fraction · len(xs))`` rows of ``xs`` (in place) with
    :func:`trajectory_points` (``speed_share`` of them in arc length); nothing is drawn when
    that count is 0."""
    m = int(round(float(fraction) * xs.shape[0]))
    if m:
        xs[:m] = trajectory_points(system, m, horizon, gen, speed_share=speed_share).to(xs)
    return xs
