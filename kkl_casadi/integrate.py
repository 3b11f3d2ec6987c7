"""Fixed-step RK4 with zero-order-hold inputs, batched in torch.

The standard protocol (docs/design.md) integrates plant and observers with RK4 and holds the
measurement constant over each step: the step from t_k to t_{k+1} uses u_k only.
"""

from __future__ import annotations

from typing import Callable

import torch

Tensor = torch.Tensor


def rk4_step(fun: Callable[[Tensor, Tensor], Tensor], x: Tensor, u: Tensor, dt: float) -> Tensor:
    """One classical RK4 step of ``x' = fun(x, u)`` with ``u`` held over the step."""
    k1 = fun(x, u)
    k2 = fun(x + 0.5 * dt * k1, u)
    k3 = fun(x + 0.5 * dt * k2, u)
    k4 = fun(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout(fun: Callable[[Tensor, Tensor], Tensor], x0: Tensor, u: Tensor, dt: float,
            *, step: Callable | None = None) -> Tensor:
    """Integrate ``x' = fun(x, u_k)`` over ``u.shape[-2]`` steps.

    Parameters
    ----------
    fun : callable ``(x (B, n), u (B, m)) -> (B, n)``
    x0 : Tensor ``(B, n)``
    u : Tensor ``(B, K, m)``; step k (t_k -> t_{k+1}) uses ``u[:, k]``.
    dt : float
    step : optional replacement of :func:`rk4_step` with the same signature.

    Returns
    -------
    Tensor ``(B, K + 1, n)``: the states at t_0, ..., t_K.
    """
    step = step or rk4_step
    xs = [x0]
    x = x0
    for k in range(u.shape[-2]):
        x = step(fun, x, u[..., k, :], dt)
        xs.append(x)
    return torch.stack(xs, dim=-2)
