"""Fixed-step RK4 with zero-order-hold inputs, batched in torch.

The standard protocol (docs/design.md) integrates plant and observers with RK4 and holds the
measurement constant over each step: the step from t_k to t_{k+1} uses u_k only.
"""

from __future__ import annotations

from typing import Callable

import torch

Tensor = torch.Tensor


def rk4_step(fun: Callable, x, u, dt: float):
    """One classical RK4 step of ``x' = fun(x, u)`` with ``u`` held over the step.

    ``x`` is a tensor, or a tuple of tensors integrated jointly (``fun`` then returns a tuple
    of the same structure: e.g. the EKF's state and covariance, or a point and its Riccati
    matrix along a characteristic).  This is the one RK4 of the toolkit.
    """
    if isinstance(x, (tuple, list)):
        return _rk4_tuple(fun, tuple(x), u, dt)
    k1 = fun(x, u)
    k2 = fun(x + 0.5 * dt * k1, u)
    k3 = fun(x + 0.5 * dt * k2, u)
    k4 = fun(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_tuple(fun, x: tuple, u, dt: float) -> tuple:
    def shift(a, h, b):
        return tuple(ai + h * bi for ai, bi in zip(a, b))

    k1 = tuple(fun(x, u))
    k2 = tuple(fun(shift(x, 0.5 * dt, k1), u))
    k3 = tuple(fun(shift(x, 0.5 * dt, k2), u))
    k4 = tuple(fun(shift(x, dt, k3), u))
    return tuple(a + (dt / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                 for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4))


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
