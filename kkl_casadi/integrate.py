"""Fixed-step RK4, batched in torch, with an input held or interpolated over each step.

:func:`rk4_step` holds its input over the step (the plant's known input, the process noise of
Test W); with ``u_next`` it interpolates the input linearly from ``u`` at the start to
``u_next`` at the end.  :func:`rollout_sampled` is the causal scheme of the continuous-time
observers of the evaluation protocol (docs/design.md, "Sample alignment"): the step from t_k
to t_{k+1} is taken once y_{k+1} has arrived, with y interpolated linearly between y_k and
y_{k+1}, so that the estimate at t_k uses y_0 … y_k and carries no lag of a held sample.
"""

from __future__ import annotations

from typing import Callable

import torch

Tensor = torch.Tensor


def midpoint(u, u_next):
    """``(u + u_next) / 2`` of two inputs of the same structure: tensors, or tuples of
    tensors and ``None`` (kept)."""
    if isinstance(u, (tuple, list)):
        return tuple(midpoint(a, b) for a, b in zip(u, u_next))
    if u is None or not isinstance(u, torch.Tensor):
        return u
    return 0.5 * (u + u_next)


def rk4_step(fun: Callable, x, u, dt: float, *, u_next=None):
    """One classical RK4 step of ``x' = fun(x, u(t))``.

    Without ``u_next`` the input ``u`` is held over the step; with it the input is linear
    from ``u`` to ``u_next`` (stages at ``u``, the midpoint twice, ``u_next``).  An input is
    a tensor, anything else passed through (a step index), or a tuple of those (interpolated
    entry by entry; an entry equal at both ends is held).

    ``x`` is a tensor, or a tuple of tensors integrated jointly (``fun`` then returns a tuple
    of the same structure: e.g. the EKF's state and covariance, or a point and its Riccati
    matrix along a characteristic).  This is the one RK4 of the toolkit.
    """
    if u_next is None:
        u0 = um = u1 = u
    else:
        u0, um, u1 = u, midpoint(u, u_next), u_next
    if isinstance(x, (tuple, list)):
        return _rk4_tuple(fun, tuple(x), (u0, um, u1), dt)
    k1 = fun(x, u0)
    k2 = fun(x + 0.5 * dt * k1, um)
    k3 = fun(x + 0.5 * dt * k2, um)
    k4 = fun(x + dt * k3, u1)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _rk4_tuple(fun, x: tuple, us, dt: float) -> tuple:
    def shift(a, h, b):
        return tuple(ai + h * bi for ai, bi in zip(a, b))

    u0, um, u1 = us
    k1 = tuple(fun(x, u0))
    k2 = tuple(fun(shift(x, 0.5 * dt, k1), um))
    k3 = tuple(fun(shift(x, 0.5 * dt, k2), um))
    k4 = tuple(fun(shift(x, dt, k3), u1))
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


def rollout_sampled(fun: Callable[[Tensor, Tensor], Tensor], x0: Tensor, v: Tensor,
                    dt: float, *, v_end: Tensor | None = None) -> Tensor:
    """Integrate ``x' = fun(x, v(t))`` through the samples ``v_0 … v_{N-1}`` causally.

    The step from t_k to t_{k+1} interpolates v linearly from ``v[:, k]`` to ``v[:, k+1]``
    (taken once ``v_{k+1}`` is known), so the state at t_k depends on ``v_0 … v_k`` only:
    the scheme of the continuous-time observers (docs/design.md, "Sample alignment").

    Parameters
    ----------
    fun : callable ``(x (B, n), v (B, m)) -> (B, n)``
    x0 : Tensor ``(B, n)``, the state at t_0
    v : Tensor ``(B, N, m)``, the input at t_0, …, t_{N-1}
    dt : float, or a sequence of the N − 1 step lengths t_{k+1} − t_k
    v_end : Tensor ``(B, N, m)``, optional
        The input at the end of each step where it differs from the next sample's (a known
        input held over the step while y is interpolated: ``v_end[:, k]`` is used at
        t_{k+1}⁻, ``v[:, k]`` at t_k⁺).

    Returns
    -------
    Tensor ``(B, N, n)``: the states at t_0, ..., t_{N-1} (``x[:, 0] = x0``).
    """
    xs = [x0]
    x = x0
    for k in range(v.shape[-2] - 1):
        end = v[..., k + 1, :] if v_end is None else v_end[..., k, :]
        x = rk4_step(fun, x, v[..., k, :], step_length(dt, k), u_next=end)
        xs.append(x)
    return torch.stack(xs, dim=-2)


def step_length(dt, k: int) -> float:
    """Step ``k`` of ``dt``: ``dt`` itself for a number, ``dt[k]`` for a sequence of step
    lengths (irregular sampling)."""
    if isinstance(dt, (list, tuple)) or getattr(dt, "ndim", 0) == 1:
        return float(dt[k])
    return dt
