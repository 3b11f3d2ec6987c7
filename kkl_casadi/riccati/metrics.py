"""Stage-1 metrics (the ``stage1`` block of metrics.json): PDRE residual, λ_min, ARE error.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ..errors import DataError
from ..sampling import trajectory_points
from ..seeding import generator
from ..weights import check_weights
from .view import stage1_view
from .network import _as_domain
from .pdre import pdre_residual

Tensor = torch.Tensor


def grid_points(lower, upper, per_dim: int) -> np.ndarray:
    """The ``per_dim ** n`` points of a regular grid of the box ``[lower, upper]``, ``(N, n)``."""
    axes = [np.linspace(lo, hi, per_dim) for lo, hi in zip(lower, upper)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(lower))


def _grid_size(nx: int, grid: int) -> int:
    # same total budget as grid**2 points in 2-D
    return max(3, int(round((grid ** 2) ** (1.0 / nx)))) if nx != 2 else grid


def _check_system_on(system_torch, x: Tensor, what: str) -> None:
    with torch.no_grad():
        for name in ("f", "A", "C"):
            val = getattr(system_torch, name)(x)
            if not torch.all(torch.isfinite(val)):
                bad = x[~torch.isfinite(val).reshape(x.shape[0], -1).all(-1)][:3]
                raise DataError(f"{name}(x) is not finite on {what} (e.g. at "
                                f"{bad.tolist()}): the domain must exclude singularities of the "
                                "model; shrink it")
            if val.abs().max() > 1e8:
                raise DataError(f"{name}(x) reaches {val.abs().max().item():.3g} on {what}: f "
                                "blows up in this domain; shrink it")


def _batched(fn, x: Tensor, chunk: int = 8192) -> Tensor:
    return torch.cat([fn(x[i:i + chunk]) for i in range(0, x.shape[0], chunk)])


def _eq_record(e) -> dict:
    return {"x": e.x.tolist(), "detectable": bool(e.detectable),
            "S": None if e.S is None else e.S.tolist(), "note": e.note}


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def stage1_metrics(model: nn.Module, system, Q: Any, R: Any, *, x_val: Tensor | None = None,
                   n_val: int = 10_000, grid: int = 201, seed: int = 0,
                   equilibria: Sequence | None = None) -> dict:
    """The ``stage1`` block of metrics.json for a trained ``P̂⁻¹`` (float64 evaluation).

    Returns
    -------
    dict
        ``pdre_residual_mse`` = mean ``‖ϱ‖_F²`` (eq:P_residual) over ``x_val`` (default:
        ``n_val`` uniform samples from a stream of ``seed`` that :func:`~.train.train_info`
        uses for nothing else — held out from training and from the choice of weights);
        ``pdre_residual_rel`` = that divided by ``‖Q‖_F²``; ``pdre_residual_rel_traj``, the
        same over ``min(n_val, 2000)`` states along noise-free trajectories from the init box
        (:func:`kkl_casadi.sampling.trajectory_points`, 30 s, another held-out stream; None
        with known inputs), where the observers run; ``lambda_min_pinv`` /
        ``lambda_max_pinv`` over a ``grid``-per-axis grid of the domain; ``equilibrium``
        (the first equilibrium, closest to the domain centre, or None),
        ``equilibrium_are_rel_err`` = ``‖P̂⁻¹(x_eq) − S‖_F/‖S‖_F`` or None with a reason in
        ``equilibrium_note``; ``equilibria`` (all, with per-equilibrium errors or, for
        non-detectable ones, ``P̂⁻¹(x_eq)``, its eigenvalues and the residual near it).
        With known inputs every point is a joint point ``(x, u)`` of ``domain ×
        input_domain`` and the equilibria are those at the centre input
        (:mod:`kkl_casadi.riccati.view`).
    """
    Qn, Rn = check_weights(Q, R, system.nx, system.ny)
    st = stage1_view(system)  # joint points (x, u) with the input frozen, for inputs
    n_in = st.n_in
    model = copy.deepcopy(model).double().eval()
    lower, upper = _as_domain(st.domain, n_in)
    lo, hi = torch.as_tensor(lower), torch.as_tensor(upper)
    if x_val is None:
        g = generator(seed, offset=7919)  # a stream of its own: held out from training
        x_val = lo + (hi - lo) * torch.rand(n_val, n_in, generator=g, dtype=torch.float64)
    x_val = x_val.double()

    def res_sq(xb):
        return pdre_residual(model, st, xb, Qn, Rn).square().sum((-1, -2)).detach()

    x_traj = None
    if not getattr(system, "nu", 0) and getattr(system, "init_box", None) is not None:
        x_traj = trajectory_points(system, min(int(n_val), 2000), 30.0,
                                   generator(seed, offset=7927))
    with torch.no_grad():
        r2 = _batched(res_sq, x_val)
        r2_traj = None if x_traj is None else _batched(res_sq, x_traj)
        xg = torch.as_tensor(grid_points(lower, upper, _grid_size(n_in, grid)))
        lam = _batched(lambda xb: torch.linalg.eigvalsh(model(xb)), xg)
    qn = float(np.sum(Qn ** 2))
    out: dict[str, Any] = {
        "pdre_residual_mse": float(r2.mean()),
        "pdre_residual_rel": float(r2.mean()) / qn if qn > 0 else None,
        "pdre_residual_max": float(r2.max()),
        "pdre_residual_rel_traj": (None if r2_traj is None or qn <= 0
                                   else float(r2_traj.mean()) / qn),
        "lambda_min_pinv": float(lam[:, 0].min()),
        "lambda_max_pinv": float(lam[:, -1].max()),
        "lambda_grid_points": int(xg.shape[0]),
        "n_val": int(x_val.shape[0]),
    }
    eqs = st.equilibria(Qn, Rn, equilibria)
    half = 0.5 * (upper - lower)
    recs = []
    for e in eqs:
        rec = _eq_record(e)
        with torch.no_grad():
            P0 = model(torch.as_tensor(e.x)).numpy()
        rec["pinv_at_eq"] = P0.tolist()
        rec["pinv_eigs_at_eq"] = np.linalg.eigvalsh(P0).tolist()
        if e.S is not None:
            rec["are_rel_err"] = float(np.linalg.norm(P0 - e.S) / np.linalg.norm(e.S))
        else:
            # report how P̂⁻¹ behaves next to a non-detectable equilibrium instead of fitting it:
            # its residual there against the floor no P̂⁻¹ can go below (f = 0 at x_eq)
            with torch.no_grad():
                r_eq = float(res_sq(torch.as_tensor(e.x)[None])[0])
            rec["residual_rel_at_eq"] = r_eq / qn if qn > 0 else None
            rec["are_residual_floor"] = e.extra.get("are_residual_floor")
            g = generator(seed, offset=104729)
            for frac in (0.05, 0.2):
                xb = torch.as_tensor(e.x) + torch.as_tensor(frac * half) * (
                    2 * torch.rand(2000, n_in, generator=g, dtype=torch.float64) - 1)
                with torch.no_grad():
                    rb = res_sq(xb)
                    lb = torch.linalg.eigvalsh(model(xb))
                rec[f"near_box_{frac}"] = {
                    "residual_mse": float(rb.mean()),
                    "lambda_max_pinv": float(lb[:, -1].max()),
                    "lambda_min_pinv": float(lb[:, 0].min())}
        recs.append(rec)
    out["equilibria"] = recs
    if recs:
        first = recs[0]
        out["equilibrium"] = first["x"]
        out["equilibrium_are_rel_err"] = first.get("are_rel_err")
        out["equilibrium_note"] = first["note"] or (
            "P̂⁻¹(x_eq) compared with the stabilizing ARE solution S of the linearization")
    else:
        out["equilibrium"] = None
        out["equilibrium_are_rel_err"] = None
        out["equilibrium_note"] = "no equilibrium of the model lies in the domain"
    return out
