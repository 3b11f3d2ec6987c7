"""Levenberg–Marquardt steps for a torch module fitted to a sum of squared residual rows.

Stage 1's objective (eq:optimization_P plus its ARE and supervised terms) is a nonlinear
least-squares problem ``min_θ ‖r(θ)‖²`` whose residual vector stacks a few entries per sample
(the upper triangle of ``ϱ(x)``, of ``P̂⁻¹(x) − Π``).  A Gauss–Newton method uses that
structure, which a first-order or quasi-Newton method (Adam, L-BFGS) only sees through the
gradient ``2Jᵀr``.  :func:`lm_step` takes one damped Gauss–Newton (Levenberg) step

.. math::  δ = -(J^T J + λ I)^{-1} J^T r = -J^T (J J^T + λ I)^{-1} r ,
           \\qquad λ = μ \\, \\overline{\\operatorname{diag}(J J^T)} ,

on the rows given (a random subset of the samples in stage 1), in the *row* (dual) form
``J Jᵀ`` when there are fewer rows than parameters and in the parameter form otherwise.  The
rows come as an object with ``values`` and ``linearize`` (:class:`DenseRows`: the per-row
Jacobian ``J`` from ``torch.func.vmap(torch.func.jacrev(·))`` over the rows; stage 1 uses
:class:`kkl_casadi.riccati.gram.FactoredRows`, which forms ``J Jᵀ`` from the layer factors).
``μ`` follows the gain ratio ``ρ = (actual decrease) / (decrease of the linear model)``
(Nielsen's rule: accepted steps shrink ``μ`` by ``max(1/3, 1 − (2ρ − 1)³)``, rejected ones
grow it by a doubling factor).

**Matrix-free steps.**  A linearization without ``K`` but with the products ``J d`` and
``Jᵀ y`` (``FactoredRows(..., solver="cg")``) is solved by conjugate gradients on the
parameter form ``(JᵀJ + λ I) δ = −Jᵀ r`` (:func:`cg_solve`), ``λ = μ · mean_r ‖J_r‖²`` — the
damping of the row form, so the exact solution is the same step; each CG iteration costs one
``J d`` and one ``Jᵀ y``, linear in the rows, where forming ``J Jᵀ`` grows with their square
and its Cholesky factor with their cube.  Started from ``δ = 0``, every CG iterate lowers the
damped model ``‖r + J δ‖² + λ ‖δ‖²``, so a truncated solve is still a descent step, judged by
the same gain ratio.

Public API: :func:`lm_step`, :func:`cg_solve`, :class:`ResidualBlock`, :class:`DenseRows`,
:class:`Linearization`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn
from torch.func import jacrev, vmap

Tensor = torch.Tensor

__all__ = ["ResidualBlock", "DenseRows", "Linearization", "cg_solve", "lm_step"]


@dataclass
class ResidualBlock:
    """Rows ``scale · fun(params, buffers, *row)`` for every row of ``args``.

    ``fun(params, buffers, *row) -> (k,)`` evaluates the module functionally
    (:func:`torch.func.functional_call`) on one row (the leading dimension of every tensor in
    ``args`` indexes the rows); the block contributes ``n_rows · k`` entries to ``r``.
    """

    fun: Callable
    args: tuple
    scale: float = 1.0

    def values(self, params, buffers) -> Tensor:
        r = vmap(self.fun, in_dims=(None, None) + (0,) * len(self.args))(
            params, buffers, *self.args)
        return self.scale * r.reshape(-1)

    def jacobian(self, params, buffers, names) -> Tensor:
        jac = vmap(jacrev(self.fun), in_dims=(None, None) + (0,) * len(self.args))(
            params, buffers, *self.args)
        n = self.args[0].shape[0]
        per_row = jac[names[0]].shape[1]
        return self.scale * torch.cat([jac[k].reshape(n * per_row, -1) for k in names], 1)


class DenseRows:
    """Stacked :class:`ResidualBlock` rows with their full per-row Jacobian ``J``.

    ``rows`` object of :func:`lm_step`: ``values(params, buffers) -> r`` and
    ``linearize(params, buffers, names, gram_dtype) -> Linearization``.  Any object with these
    two methods can replace it, e.g. one that forms ``J Jᵀ`` from a factored Jacobian
    (:class:`kkl_casadi.riccati.gram.FactoredRows`).
    """

    def __init__(self, blocks):
        self.blocks = list(blocks)

    def values(self, params, buffers) -> Tensor:
        return torch.cat([b.values(params, buffers) for b in self.blocks])

    def linearize(self, params, buffers, names, gram_dtype=None) -> "Linearization":
        r = self.values(params, buffers)
        J = torch.cat([b.jacobian(params, buffers, names) for b in self.blocks], 0)
        m, n = J.shape
        dual = m <= n
        Jg = J if gram_dtype is None else J.to(gram_dtype)
        K = (Jg @ Jg.T if dual else Jg.T @ Jg).to(J.dtype)
        del Jg
        if dual:
            def solve(L):
                d = -(J.T @ torch.cholesky_solve(r[:, None], L)[:, 0])
                return d, J @ d
        else:
            g = J.T @ r

            def solve(L):
                d = -torch.cholesky_solve(g[:, None], L)[:, 0]
                return d, J @ d
        return Linearization(r, K, solve)


@dataclass
class Linearization:
    """The linear model ``r + J δ`` of the rows at the current parameters.

    ``K`` is ``J Jᵀ`` (row form) or ``JᵀJ`` (parameter form); ``solve(L)``, given the Cholesky
    factor ``L`` of ``K + λI``, returns the step ``δ`` (flat, in parameter order) and ``J δ``;
    ``jt(y)``, where given, is ``Jᵀy`` (flat, in parameter order).  A matrix-free
    linearization has ``K = None`` and ``solve = None`` and gives ``jt``, ``jv(d) = J d`` and
    ``gram_scale = mean_r ‖J_r‖²`` (the mean diagonal of ``J Jᵀ``) instead.
    """

    r: Tensor
    K: Tensor | None
    solve: Callable | None
    jt: Callable | None = None
    jv: Callable | None = None
    gram_scale: float | None = None


def cg_solve(matvec: Callable, b: Tensor, *, max_iter: int, rtol: float) -> tuple[Tensor, int]:
    """Conjugate gradients for ``M δ = b``, ``M`` symmetric positive definite, from ``δ = 0``.

    Stops when ``‖b − M δ‖ ≤ rtol ‖b‖`` or after ``max_iter`` products ``matvec(d) = M d``.
    Returns ``δ`` and the number of products taken.
    """
    x = torch.zeros_like(b)
    res = b.clone()
    d = res.clone()
    rr = float(res @ res)
    stop = (rtol ** 2) * rr
    it = 0
    while it < max_iter and rr > stop:
        Md = matvec(d)
        it += 1
        dMd = float(d @ Md)
        if not dMd > 0:   # a lost direction (rounding): keep the iterate so far
            break
        alpha = rr / dMd
        x.add_(d, alpha=alpha)
        res.sub_(Md, alpha=alpha)
        rr_new = float(res @ res)
        d.mul_(rr_new / rr).add_(res)
        rr = rr_new
    return x, it


def lm_step(model: nn.Module, rows, mu: float, *, max_tries: int = 8,
            mu_bounds: tuple[float, float] = (1e-12, 1e6),
            gram_dtype: torch.dtype | None = None, cg_iters: int = 200,
            cg_rtol: float = 1e-6) -> dict:
    """One Levenberg–Marquardt step on ``‖r(θ)‖²``, ``r`` the stacked rows.

    The parameters of ``model`` are updated in place if a step with gain ratio ``ρ > 10⁻³``
    is found within ``max_tries`` damping values; otherwise they are left unchanged.

    Parameters
    ----------
    model : nn.Module
        Its trainable parameters are the unknowns (float64 recommended).
    rows : list of ResidualBlock, or an object like :class:`DenseRows`
        A list is wrapped in :class:`DenseRows` (full per-row Jacobian).
    mu : float
        Relative damping (``λ = μ · mean diag(K)``), carried from step to step.
    max_tries : int
        Damping increases tried before the step is given up.
    mu_bounds : (float, float)
    gram_dtype : torch dtype, optional
        Form ``K`` in this dtype (``torch.float32`` is faster on CPU but makes the step
        inexact; the gain ratio, in the residual's dtype, still decides).
    cg_iters, cg_rtol : int, float
        A matrix-free linearization (``K`` None): at most ``cg_iters`` CG iterations per
        damping value, stopped at the relative residual ``cg_rtol`` (:func:`cg_solve`).

    Returns
    -------
    dict with ``mu`` (for the next step), ``loss_before``, ``loss_after`` (``‖r‖²`` on these
    rows), ``accepted``, ``tries``, ``rows``, and for a matrix-free step ``cg_iters`` (the CG
    iterations of all tries).
    """
    if isinstance(rows, (list, tuple)):
        rows = DenseRows(rows)
    named = [(k, p) for k, p in model.named_parameters() if p.requires_grad]
    names = [k for k, _ in named]
    params = {k: p.detach() for k, p in named}
    buffers = {k: b for k, b in model.named_buffers()}
    sizes = [p.numel() for _, p in named]
    with torch.no_grad():
        lin = rows.linearize(params, buffers, names, gram_dtype)
        r, K = lin.r, lin.K
        f0 = float(r.square().sum())
        nu, out = 2.0, {"accepted": False, "loss_before": f0, "loss_after": f0,
                        "rows": r.numel()}
        if K is None:
            scale = float(lin.gram_scale) or 1.0
            g = lin.jt(r)
            out["cg_iters"] = 0
        else:
            scale = float(K.diagonal().mean()) or 1.0
            eye = torch.eye(K.shape[0], dtype=K.dtype, device=K.device)
        tries = 0
        while tries < max_tries:
            tries += 1
            if K is None:
                # (JᵀJ + λI) δ = −Jᵀr, the normal equations of the damped step
                d, its = cg_solve(lambda v, lam=mu * scale: lin.jt(lin.jv(v)) + lam * v, -g,
                                  max_iter=cg_iters, rtol=cg_rtol)
                out["cg_iters"] += its
                Jd = lin.jv(d)
            else:
                L, info = torch.linalg.cholesky_ex(K + (mu * scale) * eye)
                if int(info) != 0:
                    mu = min(mu * nu, mu_bounds[1])
                    nu *= 2
                    continue
                d, Jd = lin.solve(L)
            steps = dict(zip(names, torch.split(d, sizes)))
            trial = {k: params[k] + steps[k].reshape(params[k].shape) for k in names}
            f1 = float(rows.values(trial, buffers).square().sum())
            pred = f0 - float((r + Jd).square().sum())
            rho = (f0 - f1) / pred if pred > 0 else -1.0
            if math.isfinite(f1) and rho > 1e-3:
                for k, p in named:
                    p.copy_(trial[k])
                mu = max(mu * max(1 / 3, 1 - (2 * rho - 1) ** 3), mu_bounds[0])
                out.update(accepted=True, loss_after=f1)
                break
            mu = min(mu * nu, mu_bounds[1])
            nu *= 2
        out.update(mu=mu, tries=tries)
    return out
