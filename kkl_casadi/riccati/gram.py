"""Gauss–Newton Gram matrix ``J Jᵀ`` of stage-1 rows from the layer factors of InfoInvNet.

Stage 1's Levenberg–Marquardt polish (:func:`kkl_casadi.least_squares.lm_step`, row form)
needs ``K = J Jᵀ`` for a few thousand residual rows ``r`` (entries of ``ϱ(x)``, eq:P_residual,
and of ``P̂⁻¹(x) − Π``) against the ~10⁴ weights of :class:`~kkl_casadi.riccati.InfoInvNet`.
Forming the full per-row Jacobian and multiplying it out costs ``rows² × weights``.  The MLP
gives the Jacobian a structure that makes this exact product cheaper: a linear layer
``z = W a + b`` is used at the sample (input ``a``), in the forward-mode tangent of
``L_f P̂⁻¹`` (``ż = W ȧ``) and at the anchor (``z_a = W a_a + b``, see ``InfoInvNet``), so the
gradient of one row with respect to ``[W b]`` is a sum of three outer products

.. math::  \\frac{∂r}{∂[W\\,b]} = U \\tilde a^T + V \\tilde{\\dot a}^T + U_a \\tilde a_a^T ,
           \\qquad \\tilde a = [a; 1],\\; \\tilde{\\dot a} = [\\dot a; 0],\\;
           \\tilde a_a = [a_a; 1],

with ``U = ∂r/∂z``, ``V = ∂r/∂ż``, ``U_a = ∂r/∂z_a`` (vectors of the layer's width).  Hence

.. math::  (J J^T)_{rs} = \\sum_{\\text{layers}} \\sum_{c, c'}
           (U^c_r \\cdot U^{c'}_s)\\,(\\tilde a^c_r \\cdot \\tilde a^{c'}_s),

a handful of ``rows × rows`` products over the layer widths instead of one over all weights,
and ``Jᵀy`` is ``Σ_c U^{cT} diag(y) Ã^c`` per layer, ``J d`` the row sums
``Σ_c (U^c ∘ Ã^c D^T) 1`` for a layer step ``D = [ΔW Δb]``: the matrix-free LM step
(``solver="cg"``) uses only these two products, never ``K``: a cost linear in the rows.
``U, V, U_a`` come from one ``vmap(jacrev(·))`` with respect to zero "probes" added to
``z, ż, z_a`` of the hand-written forward and forward-mode tangent of the MLP
(:meth:`InfoInvNet.mlp_with_tangent`).  Exact:
``tests/test_riccati_gram.py`` checks ``K``, ``r`` and ``Jᵀy`` against the dense
:class:`~kkl_casadi.least_squares.DenseRows` at 1e-12.

Public API: :class:`FactoredBlock`, :class:`FactoredRows`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn
from torch.func import jacrev, jvp, vmap

from ..errors import ConfigError
from ..least_squares import Linearization

Tensor = torch.Tensor

__all__ = ["FactoredBlock", "FactoredRows"]

#: layers narrower than this (input or output width) get their per-row gradients formed
#: explicitly (cheap: e.g. 64×3) and multiplied in one product with the other narrow layers
_FACTOR_MIN_WIDTH = 16


@dataclass
class FactoredBlock:
    """Rows ``scale · fun(P, Ṗ, *rest)`` at the states ``x``.

    ``P = P̂⁻¹(x)``; ``Ṗ`` its directional derivative along ``v`` (``L_f P̂⁻¹`` for
    ``v = f(x)``), or ``None`` when ``v`` is ``None``.  ``fun`` acts on one row: ``P (nx, nx)``
    and the row's slices of ``rest``; it returns a vector ``(k,)``.
    """

    fun: Callable
    x: Tensor
    v: Tensor | None = None
    rest: tuple = ()
    scale: float = 1.0


def _linear_layers(model) -> list[int]:
    mods = list(model.mlp)
    lin = [i for i, m in enumerate(mods) if isinstance(m, nn.Linear)]
    ok = (len(mods) == 2 * len(lin) - 1 and lin == list(range(0, len(mods), 2))
          and all(isinstance(m, nn.Tanh) for m in mods[1::2]))
    if not ok:
        raise ConfigError("FactoredRows needs InfoInvNet's MLP layout (Linear, Tanh, ..., Linear)")
    return lin


class FactoredRows:
    """``rows`` for :func:`~kkl_casadi.least_squares.lm_step` on an InfoInvNet (row form).

    Parameters
    ----------
    model : InfoInvNet
        Float64 recommended; its parameters are the unknowns.
    blocks : list of FactoredBlock
    solver : {"cholesky", "cg"}
        ``"cholesky"``: :meth:`linearize` forms ``K = J Jᵀ``; ``"cg"``: it gives the products
        ``J d``, ``Jᵀ y`` and the mean of ``diag(J Jᵀ)`` from the same factors, for the
        matrix-free steps of :func:`~kkl_casadi.least_squares.lm_step` (cost linear in the
        rows).
    """

    def __init__(self, model, blocks, solver="cholesky"):
        if solver not in ("cholesky", "cg"):
            raise ConfigError(f"solver must be 'cholesky' or 'cg', got {solver!r}")
        self.model, self.blocks, self.solver = model, list(blocks), solver
        self.lin = _linear_layers(model)

    # -- one row, functional in the probes ------------------------------------------------
    def _row_fn(self, blk, params):
        model = self.model

        def row(probes, x, v, *rest):
            s = (x - model._centre) / model._half
            ds = None if v is None else v / model._half
            raw, rawd, _ = model.mlp_with_tangent(params, s, ds, probes)
            if rawd is None:
                P, Pd = model.from_raw(raw), None
            else:
                P, Pd = jvp(model.from_raw, (raw,), (rawd,))
            return blk.scale * blk.fun(P, Pd, *rest)

        return row

    def _zero_probes(self, params):
        p0 = []
        for i in self.lin:
            w = params[f"mlp.{i}.bias"]
            p0.append((torch.zeros_like(w), torch.zeros_like(w), torch.zeros_like(w)))
        return p0

    def _map(self, fn, blk, probes):
        has_v = blk.v is not None
        in_dims = (None, 0, 0 if has_v else None) + (0,) * len(blk.rest)
        return vmap(fn, in_dims=in_dims)(probes, blk.x, blk.v, *blk.rest)

    def values(self, params, buffers=None) -> Tensor:
        p0 = self._zero_probes(params)
        return torch.cat([self._map(self._row_fn(b, params), b, p0).reshape(-1)
                          for b in self.blocks])

    # -- the linear model -----------------------------------------------------------------
    def _factors(self, params):
        """``r``, ``Uc[j] = (U, V, U_a)`` per row, ``Ac[j] = (ã, ã̇)`` per row and the anchor
        inputs ``ã_a`` of every linear layer ``j`` (None without an anchor)."""
        model, lin = self.model, self.lin
        p0 = self._zero_probes(params)
        rs, U = [], [[[], [], []] for _ in lin]   # U[j][c]: (rows, out_j) blocks, c = p, t, a
        A = [[[], []] for _ in lin]                 # A[j][c]: (rows, in_j + 1), c = p, t
        a_anchor = None
        for blk in self.blocks:
            fn = self._row_fn(blk, params)

            def fn_aux(*a, fn=fn):  # the rows ride along with their Jacobian: one forward
                out = fn(*a)
                return out, out

            jac, r = self._map(jacrev(fn_aux, has_aux=True), blk, p0)  # [j][c]: (n, k, out_j)
            n, k = r.shape
            rs.append(r.reshape(-1))
            s = (blk.x - model._centre) / model._half
            ds = None if blk.v is None else blk.v / model._half
            _, _, inputs = model.mlp_with_tangent(params, s, ds)
            for j, (a, ad, _aa) in enumerate(inputs):
                for c in range(3):
                    U[j][c].append(jac[j][c].reshape(n * k, -1))
                one = torch.ones_like(a[:, :1])
                ap = torch.cat([a, one], 1)
                at = torch.cat([torch.zeros_like(a) if ad is None else ad, 0 * one], 1)
                A[j][0].append(ap.repeat_interleave(k, 0))
                A[j][1].append(at.repeat_interleave(k, 0))
            if model._has_anchor:
                a_anchor = [torch.cat([aa, torch.ones_like(aa[:1])]) for _, _, aa in inputs]
        r = torch.cat(rs)
        Uc = [[torch.cat(U[j][c]) for c in range(3)] for j in range(len(lin))]
        Ac = [[torch.cat(A[j][c]) for c in range(2)] for j in range(len(lin))]
        return r, Uc, Ac, a_anchor

    def _check_names(self, names):
        missing = [nm for nm in names if not any(nm in (f"mlp.{i}.weight", f"mlp.{i}.bias")
                                                  for i in self.lin)]
        if missing:
            raise ConfigError(f"FactoredRows: parameters outside the MLP: {missing}")

    def _jt(self, Uc, Ac, a_anchor, names):
        def jt(y):  # Jᵀy in the order of ``names``
            grads = {}
            for j, i in enumerate(self.lin):
                up, ut, ua = Uc[j]
                ap, at = Ac[j]
                g = up.T @ (y[:, None] * ap) + ut.T @ (y[:, None] * at)
                if a_anchor is not None:
                    g = g + (ua.T @ y)[:, None] * a_anchor[j][None, :]
                grads[f"mlp.{i}.weight"], grads[f"mlp.{i}.bias"] = g[:, :-1], g[:, -1]
            return torch.cat([grads[nm].reshape(-1) for nm in names])
        return jt

    def linearize(self, params, buffers, names, gram_dtype=None) -> Linearization:
        """The rows and their linear model at ``params``: ``K = J Jᵀ`` (``solver="cholesky"``)
        or the products ``J d``, ``Jᵀ y`` (``"cg"``)."""
        self._check_names(names)
        r, Uc, Ac, a_anchor = self._factors(params)
        if self.solver == "cg":
            return self._matrix_free(params, names, r, Uc, Ac, a_anchor)
        lin = self.lin
        dt = r.dtype if gram_dtype is None else gram_dtype
        m = r.numel()
        K = torch.zeros(m, m, dtype=dt, device=r.device)
        C = torch.zeros_like(K)   # cross-channel terms; K += C + Cᵀ at the end
        narrow = []               # per-row gradients of the narrow layers, one product
        for j in range(len(lin)):
            up, ut, ua = (u.to(dt) for u in Uc[j])
            ap, at = (a.to(dt) for a in Ac[j])
            aa = None if a_anchor is None else a_anchor[j].to(dt)
            if min(up.shape[1], ap.shape[1]) < _FACTOR_MIN_WIDTH:
                g = up[:, :, None] * ap[:, None, :] + ut[:, :, None] * at[:, None, :]
                if aa is not None:
                    g = g + ua[:, :, None] * aa[None, None, :]
                narrow.append(g.reshape(m, -1))
                continue
            K.addcmul_(up @ up.T, ap @ ap.T)
            K.addcmul_(ut @ ut.T, at @ at.T)
            C.addcmul_(up @ ut.T, ap @ at.T)
            if aa is not None:
                K.add_(ua @ ua.T, alpha=float(aa @ aa))
                C.addcmul_(up @ ua.T, (ap @ aa)[:, None])
                C.addcmul_(ut @ ua.T, (at @ aa)[:, None])
        if narrow:
            D = torch.cat(narrow, 1)
            K.addmm_(D, D.T)
            del D
        K += C
        K += C.T
        del C
        K = K.to(r.dtype)
        jt = self._jt(Uc, Ac, a_anchor, names)

        def solve(L):
            y = torch.cholesky_solve(r[:, None], L)[:, 0]
            return -jt(y), -(K @ y)

        return Linearization(r, K, solve, jt)

    def _matrix_free(self, params, names, r, Uc, Ac, a_anchor) -> Linearization:
        """``J d`` and ``Jᵀ y`` from the factors: a row's derivative along a step ``D = [ΔW Δb]``
        of layer ``j`` is ``U·(D ã) + V·(D ã̇) + U_a·(D ã_a)``; the mean of ``‖J_r‖²``
        expands the same sum of outer products."""
        lin = self.lin
        shapes = {nm: params[nm].shape for nm in names}
        sizes = [params[nm].numel() for nm in names]
        jt = self._jt(Uc, Ac, a_anchor, names)

        def jv(d):  # J d, d flat in the order of ``names``
            parts = dict(zip(names, torch.split(d, sizes)))
            out = torch.zeros_like(r)
            for j, i in enumerate(lin):
                wn, bn = f"mlp.{i}.weight", f"mlp.{i}.bias"
                W = parts[wn].reshape(shapes[wn]) if wn in parts else \
                    torch.zeros_like(self.model.get_parameter(wn), dtype=r.dtype)
                b = parts[bn] if bn in parts else \
                    torch.zeros_like(self.model.get_parameter(bn), dtype=r.dtype)
                D = torch.cat([W, b[:, None]], 1)              # (out_j, in_j + 1)
                up, ut, ua = Uc[j]
                ap, at = Ac[j]
                out += (up * (ap @ D.T)).sum(1) + (ut * (at @ D.T)).sum(1)
                if a_anchor is not None:
                    out += ua @ (D @ a_anchor[j])
            return out

        diag = torch.zeros_like(r)   # ‖J_r‖² = Σ_j ‖U ãᵀ + V ã̇ᵀ + U_a ã_aᵀ‖_F²
        for j in range(len(lin)):
            up, ut, ua = Uc[j]
            ap, at = Ac[j]
            terms = [(up, ap), (ut, at)]
            if a_anchor is not None:
                terms.append((ua, a_anchor[j].expand_as(ap)))
            for c, (u1, a1) in enumerate(terms):
                for c2 in range(c, len(terms)):
                    u2, a2 = terms[c2]
                    diag += (1.0 if c2 == c else 2.0) * (u1 * u2).sum(1) * (a1 * a2).sum(1)
        return Linearization(r, None, None, jt, jv, float(diag.mean()))
