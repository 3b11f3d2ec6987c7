"""The inverse-PDRE residual ϱ(x) of eq:P_residual, batched in torch.

.. math::  ϱ(x) = -L_f \\hat P^{-1} + \\hat P^{-1} A^T + A \\hat P^{-1}
                 - \\hat P^{-1} C^T R^{-1} C \\hat P^{-1} + Q
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, DataError
from .network import InfoInvNet

Tensor = torch.Tensor


def _as_matrix(M: Any, n: int, like: Tensor, name: str) -> Tensor:
    if isinstance(M, Tensor):
        M = M.detach().to(dtype=like.dtype, device=like.device)
        if M.ndim == 0:
            M = M * torch.eye(n, dtype=like.dtype, device=like.device)
    else:
        arr = np.asarray(M, dtype=float)
        if arr.ndim == 0:
            arr = float(arr) * np.eye(n)
        M = torch.as_tensor(arr, dtype=like.dtype, device=like.device)
    if M.shape != (n, n):
        raise ConfigError(f"{name} must be a scalar or {n}x{n}, got shape {tuple(M.shape)}")
    return M


def pdre_terms(system_torch, x: Tensor, R: Any) -> tuple[Tensor, Tensor, Tensor]:
    """The state-only factors of eq:P_residual at ``x``: ``f(x)`` (the tangent ``L_f`` follows:
    ``(f(x, u), 0)`` for a joint point of a system with inputs,
    :class:`~kkl_casadi.riccati.view.FrozenInputView`), ``A(x)``,
    ``C(x)ᵀR⁻¹C(x)``; pass them as ``terms=`` to :func:`pdre_residual` to evaluate the residual
    on a fixed sample many times (the L-BFGS polish) without re-evaluating the model."""
    if not isinstance(x, Tensor):
        raise DataError(f"x must be a torch.Tensor, got {type(x).__name__}")
    if not torch.all(torch.isfinite(x)):
        raise DataError("x contains NaN or inf")
    fx, Ax, Cx = system_torch.f(x), system_torch.A(x), system_torch.C(x)
    nx = Ax.shape[-1]  # the state part of x (all of it, or x of a joint point (x, u))
    if fx.shape != x.shape or Ax.shape[-2:] != (nx, nx) or nx > x.shape[-1]:
        raise DataError(f"system shapes do not match x {tuple(x.shape)}: f {tuple(fx.shape)}, "
                        f"A {tuple(Ax.shape)}")
    Rm = _as_matrix(R, Cx.shape[-2], x, "R")
    return fx, Ax, Cx.transpose(-1, -2) @ torch.linalg.solve(Rm, Cx)


def pdre_residual(info_inv, system_torch, x: Tensor, Q: Any, R: Any, *,
                  return_value: bool = False, terms: tuple | None = None):
    """Residual of the inverse PDRE, eq:P_residual, at states ``x``.

    .. math::  ϱ(x) = -L_f \\hat P^{-1}(x) + \\hat P^{-1} A(x)^T + A(x) \\hat P^{-1}
                     - \\hat P^{-1} C(x)^T R^{-1} C(x) \\hat P^{-1} + Q

    ``L_f P̂⁻¹(x) = d/dt P̂⁻¹(x + t f(x))|_{t=0}`` is one forward-mode directional derivative
    (``torch.func.jvp`` with tangent ``f(x)``; :meth:`InfoInvNet.jvp` for an InfoInvNet), never
    a full Jacobian or finite difference.

    Parameters
    ----------
    info_inv : callable
        ``x (..., nx) -> (..., nx, nx)``; must act pointwise over leading dimensions.
    system_torch : object
        With callables ``f`` ``(..., nx)->(..., nx)``, ``A`` ``(..., nx)->(..., nx, nx)``,
        ``C`` ``(..., nx)->(..., ny, nx)`` (``SymbolicSystem.to_torch()``).
    x : Tensor ``(..., nx)``
    Q : ``(nx, nx)`` or scalar;  R : ``(ny, ny)`` or scalar (not re-validated here: see
        :func:`kkl_casadi.weights.check_weights`).
    return_value : bool
        Also return ``P̂⁻¹(x)``.
    terms : tuple, optional
        ``pdre_terms(system_torch, x, R)`` computed once for this ``x`` (then ``R`` is unused).

    Returns
    -------
    rho : Tensor ``(..., nx, nx)`` (and ``P̂⁻¹(x)`` if ``return_value``).
    """
    fx, Ax, CtRinvC = pdre_terms(system_torch, x, R) if terms is None else terms
    Qm = _as_matrix(Q, Ax.shape[-1], x, "Q")
    if isinstance(info_inv, InfoInvNet):
        Pi, LfPi = info_inv.jvp(x, fx)
    else:
        Pi, LfPi = torch.func.jvp(info_inv, (x,), (fx,))
    rho = pdre_rho(Pi, LfPi, Ax, CtRinvC, Qm)
    return (rho, Pi) if return_value else rho


def pdre_rho(Pi: Tensor, LfPi: Tensor, Ax: Tensor, CtRinvC: Tensor, Qm: Tensor) -> Tensor:
    """eq:P_residual from its parts: ``−L_f Π + ΠAᵀ + AΠ − ΠCᵀR⁻¹CΠ + Q``."""
    PiAt = Pi @ Ax.transpose(-1, -2)
    return -LfPi + PiAt + PiAt.transpose(-1, -2) - Pi @ CtRinvC @ Pi + Qm
