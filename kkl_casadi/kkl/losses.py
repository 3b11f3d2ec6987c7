"""Stage-2 losses and the effective gains Ψ̂_KKL / ψ̂, and the losses.

Notation (paper §3–§5): observer ``ż = φ̂(z, y)``, ``x̂ = τ̂(z)``; immersion ``T̂``.

* Prop. 2 (eq:dyn_obs_exact_e): latent gain, ``nx × nz``::

      ψ(x̂) = −A(x̂) ∂τ̂/∂z(T̂(x̂)) + ∂τ̂/∂z(T̂(x̂)) ∂φ̂/∂z(T̂(x̂), h(x̂))
             + ∂²τ̂/∂z²(T̂(x̂)) · φ̂(T̂(x̂), h(x̂)),

  and the effective gain ``Ψ̂_KKL(x̂) = −ψ(x̂) ∂T̂/∂x(x̂)`` (eq:kkl_local_dynamics_Psi).
  The second-order term is the directional derivative of the Jacobian ∂τ̂/∂z in the direction
  φ̂: ``jvp(jacrev(τ̂), (z,), (φ̂,))`` — the Hessian is never materialised.
* Optimal gain (§4.2): ``Ψ̂_opt(x̂) = P̂⁻¹(x̂) C(x̂)ᵀ R⁻¹ C(x̂)``.
* Losses (eq:loss_L): ``ℓ_pde = |∂T̂/∂x f − φ̂(T̂(x), h(x))|²``, ``ℓ_inv = |τ̂(T̂(x)) − x|²``,
  ``ℓ_opt`` (paper) ``= |(Ψ̂_opt(x̂) − Ψ̂_KKL(x̂))(x − x̂)|²`` with ``x̂ = τ̂(z_pert)``,
  ``z_pert`` uniform in the ball ``B_r(T̂(x))``; ``ℓ_opt`` (latent, beyond the paper)
  ``= |(ψ̂(x̂) + Ψ̂_opt(x̂) ∂τ̂/∂z(T̂(x̂))) e|²`` with ``x̂ = τ̂(T̂(x) + e)``, e in the same ball:
  the full condition ψ = −Ψ_opt ∂τ̂/∂z on every latent direction (also the transversal ones),
  plus the measurement gain ``∂τ̂/∂z ∂φ̂/∂y = P̂⁻¹CᵀR⁻¹`` (see :func:`kkl_losses`).

All functions are batched over a leading sample dimension and vectorised with ``torch.func``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch


from torch.func import jacrev, jvp, vmap

from ..errors import ConfigError

Tensor = torch.Tensor


class Bound(NamedTuple):
    """The stage-2 callables of one batch, functions of the state ``x`` alone (see
    :func:`bind_input`)."""

    x: Tensor
    f: Callable
    h: Callable
    A: Callable
    C: Callable
    info_inv: Callable
    phi: Callable
    phi_jac: Callable | None
    phi_jac_y: Callable | None


def bind_input(xi: Tensor, nx: int, tsys, info_inv: Callable, phi: Callable,
               phi_jac: Callable | None = None, phi_jac_y: Callable | None = None, *,
               latent_input: Callable | None = None) -> Bound:
    """Split a batch of samples into states and known inputs and bind the input.

    For an autonomous system ``xi`` is ``x (B, nx)`` and the callables are returned as they
    are.  With known inputs ``xi = (x, u) (B, nx + nu)``, a sample of ``domain ×
    input_domain``: the input of every sample is held (the loss is taken pointwise in
    ``(x, u)``, eq:loss_L with ``f(x, u)``, ``h(x, u)``, ``A(x, u)``, ``C(x, u)``,
    ``P̂⁻¹(x, u)`` and ``φ̂(z, y, u)``), and ``∂φ̂/∂y`` keeps the ``ny`` measurement columns
    of φ̂'s input Jacobian.  The bound callables act on the same batch (``B`` rows) only.

    ``tsys`` is the exported system (:meth:`SymbolicSystem.to_torch`, modules of ``(x, u)``
    with inputs); ``latent_input(y, u)`` makes φ̂'s input (:meth:`KKLModel.latent_input`).
    With inputs ``phi_jac``, ``phi_jac_y`` and ``latent_input`` are required (the bound
    callables act on the whole batch, so the generic per-sample ``vmap(jacrev)`` fallbacks
    of :func:`psi_latent` and :func:`kkl_residuals` cannot be used).
    """
    if xi.shape[-1] == nx:
        return Bound(xi, tsys.f, tsys.h, tsys.A, tsys.C, info_inv, phi, phi_jac, phi_jac_y)
    if phi_jac is None or phi_jac_y is None or latent_input is None:
        # the bound callables hold the whole batch's u: they cannot be vmapped per sample,
        # and φ̂'s input must be scaled as the model scales it
        raise ConfigError("with known inputs bind_input needs the closed-form phi_jac and "
                          "phi_jac_y and the model's latent_input")
    x, u = xi[..., :nx], xi[..., nx:]
    ny = int(tsys.ny)
    v = latent_input
    return Bound(x, lambda s: tsys.f(s, u), lambda s: tsys.h(s, u), lambda s: tsys.A(s, u),
                 lambda s: tsys.C(s, u), lambda s: info_inv(torch.cat([s, u], -1)),
                 lambda z, y: phi(z, v(y, u)), lambda z, y: phi_jac(z, v(y, u)),
                 lambda z, y: phi_jac_y(z, v(y, u))[..., :ny])


def _mv(M: Tensor, v: Tensor) -> Tensor:
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def psi_latent(T: Callable, tau: Callable, phi: Callable, A: Callable, h: Callable,
               xhat: Tensor, *, return_parts: bool = False, phi_jac: Callable | None = None):
    """Latent gain ψ̂(x̂) of Prop. 2 (eq:dyn_obs_exact_e), batched.

    Parameters
    ----------
    T : callable ``(nx,) -> (nz,)`` (and batched), the immersion T̂
    tau : callable ``(nz,) -> (nx,)``, the left inverse τ̂
    phi : callable ``(z (nz,), y (ny,)) -> (nz,)``, the latent dynamics φ̂
    A : callable ``(B, nx) -> (B, nx, nx)``, ∂f/∂x
    h : callable ``(B, nx) -> (B, ny)``
    xhat : Tensor ``(B, nx)``
    phi_jac : callable ``(z (B, nz), y (B, ny)) -> (φ̂ (B, nz), ∂φ̂/∂z (B, nz, nz))``, optional
        Closed-form Jacobian of φ̂ (e.g. :meth:`NodeREN.apply_jac`); default: ``vmap(jacrev)``.

    Returns
    -------
    psi : Tensor ``(B, nx, nz)``; with ``return_parts`` also a dict holding ``JT``
    (∂T̂/∂x(x̂), ``(B, nz, nx)``), ``Jtau`` (∂τ̂/∂z(T̂(x̂)), ``(B, nx, nz)``), ``z0``.
    """
    z0 = T(xhat)
    y0 = h(xhat)
    Ax = A(xhat)
    JT = vmap(jacrev(T))(xhat)
    if phi_jac is not None:
        phi0, Jphi = phi_jac(z0, y0)
    else:
        phi0 = phi(z0, y0)
        Jphi = vmap(jacrev(phi, argnums=0))(z0, y0)

    def jac_and_dir(z, v):
        return jvp(jacrev(tau), (z,), (v,))

    Jtau, dJtau = vmap(jac_and_dir)(z0, phi0)
    psi = -Ax @ Jtau + Jtau @ Jphi + dJtau
    if return_parts:
        return psi, {"JT": JT, "Jtau": Jtau, "z0": z0}
    return psi


def psi_kkl(T, tau, phi, A, h, xhat: Tensor, *, phi_jac: Callable | None = None) -> Tensor:
    """Effective gain ``Ψ̂_KKL(x̂) = −ψ̂(x̂) ∂T̂/∂x(x̂)`` (eq:kkl_local_dynamics_Psi), ``(B, nx, nx)``."""
    psi, parts = psi_latent(T, tau, phi, A, h, xhat, return_parts=True, phi_jac=phi_jac)
    return -psi @ parts["JT"]


def psi_opt(info_inv: Callable, C: Callable, R_inv: Tensor, xhat: Tensor) -> Tensor:
    """Optimal gain ``Ψ̂_opt(x̂) = P̂⁻¹(x̂) C(x̂)ᵀ R⁻¹ C(x̂)`` (§4.2), ``(B, nx, nx)``."""
    Cx = C(xhat)
    return info_inv(xhat) @ Cx.transpose(-1, -2) @ R_inv.to(Cx) @ Cx


def sample_ball(n: int, dim: int, radius: float, generator: torch.Generator | None,
                dtype=torch.float64) -> Tensor:
    """``n`` points uniform in the Euclidean ball of radius ``radius`` in ℝ^dim."""
    g = torch.randn(n, dim, generator=generator, dtype=dtype)
    g = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    r = radius * torch.rand(n, 1, generator=generator, dtype=dtype) ** (1.0 / dim)
    return g * r


def kkl_residuals(T, tau, phi, f, h, A, C, info_inv, R_inv: Tensor, x: Tensor, e: Tensor, *,
                  l_opt: str | None, with_diagnostics: bool = False,
                  phi_jac: Callable | None = None, phi_jac_y: Callable | None = None,
                  pde_state: bool = False) -> dict[str, Tensor]:
    """Per-sample residuals of eq:loss_L, whose squared norms :func:`kkl_losses` averages.

    Arguments as in :func:`kkl_losses`.  Returns ``pde`` ``(B, nz)`` (∂T̂/∂x f − φ̂(T̂, h)),
    ``inv`` ``(B, nx)`` (τ̂(T̂(x)) − x) and, when ``l_opt`` is given or ``with_diagnostics``,
    ``paper`` ``(B, nx)`` ((Ψ̂_opt − Ψ̂_KKL)(x − x̂)), ``latent`` ``(B, nx)``
    ((ψ̂ + Ψ̂_opt ∂τ̂/∂z) e), ``gain`` ``(B, nx, ny)`` (∂τ̂/∂z ∂φ̂/∂y − K̂ at z + e; only for
    ``l_opt="latent"`` or ``with_diagnostics``), and with ``with_diagnostics`` ``K`` (K̂) and
    ``opt_ref`` (Ψ̂_opt(x − x̂)).  With ``pde_state`` (or ``with_diagnostics``) also
    ``pde_state`` ``(B, nx)``: ∂τ̂/∂z(T̂(x)) (∂T̂/∂x f − φ̂(T̂, h)), the ℓ_pde residual in the
    state's units (see :func:`kkl_losses`).  A Gauss–Newton method (:mod:`.polish`) uses the
    residuals themselves.
    """
    if l_opt not in (None, "paper", "latent"):
        raise ConfigError(f"l_opt must be 'paper', 'latent' or None, got {l_opt!r}")
    z, dTf = jvp(T, (x,), (f(x),))
    hx = h(x)
    pde = dTf - phi(z, hx)
    if pde_state or with_diagnostics:
        # the latent residual as the estimate sees it: x̂ = τ̂(z) moves by ∂τ̂/∂z δz (one
        # forward-mode product, no Jacobian)
        tz, out_state = jvp(tau, (z,), (pde,))
        out = {"pde": pde, "inv": tz - x, "pde_state": out_state}
    else:
        out = {"pde": pde, "inv": tau(z) - x}
    if l_opt is None and not with_diagnostics:
        return out
    xhat = tau(z + e)
    psi, parts = psi_latent(T, tau, phi, A, h, xhat, return_parts=True, phi_jac=phi_jac)
    Cx = C(xhat)
    K = info_inv(xhat) @ Cx.transpose(-1, -2) @ R_inv.to(Cx)      # K̂ = P̂⁻¹CᵀR⁻¹
    Popt = K @ Cx                                                   # Ψ̂_opt (§4.2)
    dx = x - xhat
    Pkkl = -psi @ parts["JT"]
    out["paper"] = _mv(Popt - Pkkl, dx)
    out["latent"] = _mv(psi + Popt @ parts["Jtau"], e)
    if l_opt == "latent" or with_diagnostics:
        # measurement gain at the latent point itself (z + e, off the manifold): the noise in
        # y reaches x̂ through ∂τ̂/∂z(z + e) ∂φ̂/∂y(z + e, y), whatever the latent deviation
        zp = z + e
        Jy = phi_jac_y(zp, hx) if phi_jac_y is not None else \
            vmap(jacrev(phi, argnums=1))(zp, hx)
        out["gain"] = vmap(jacrev(tau))(zp) @ Jy - K
    if with_diagnostics:
        out["K"] = K
        out["opt_ref"] = _mv(Popt, dx)
    return out


def gain_scale(ny: int, y_radius: float) -> float:
    """``E_δy |M δy|² = gain_scale · ‖M‖_F²`` for δy uniform in the ball of radius ``y_radius``
    of ℝ^ny."""
    return y_radius ** 2 / (ny + 2)


def kkl_losses(T, tau, phi, f, h, A, C, info_inv, R_inv: Tensor, x: Tensor, e: Tensor, *,
               l_opt: str | None, with_diagnostics: bool = False,
               phi_jac: Callable | None = None, phi_jac_y: Callable | None = None,
               w_gain: float = 1.0, y_radius: float = 0.1,
               pde_state: bool = False) -> dict[str, Tensor]:
    """Per-batch means of ℓ_pde, ℓ_inv and ℓ_opt (eq:loss_L), and optionally ℓ_pde in the
    state's units.

    Parameters
    ----------
    T, tau, phi : callables as in :func:`psi_latent` (T and tau also batched)
    f, h, A, C : system callables (batched)
    info_inv : callable ``(B, nx) -> (B, nx, nx)``, the frozen P̂⁻¹
    R_inv : Tensor ``(ny, ny)``
    x : Tensor ``(B, nx)``, samples of the domain
    e : Tensor ``(B, nz)``, latent perturbations (uniform in the ball B_r(0))
    l_opt : ``"paper"``, ``"latent"`` or None (ℓ_opt not computed)
    phi_jac : callable, optional
        Closed-form ``(φ̂, ∂φ̂/∂z)``, passed to :func:`psi_latent`.
    phi_jac_y : callable ``(z, y) -> ∂φ̂/∂y (B, nz, ny)``, optional
        Closed-form measurement Jacobian for the gain term (e.g. :meth:`NodeREN.apply_jac_y`);
        default: ``vmap(jacrev)``.
    w_gain, y_radius : float
        Weight and measurement-perturbation radius of the gain term of the latent ℓ_opt
        (below).
    pde_state : bool
        Also return ``l_pde_state = mean |∂τ̂/∂z(T̂(x)) (∂T̂/∂x f − φ̂(T̂(x), h(x)))|²``
        (below); always with ``with_diagnostics``.
    with_diagnostics : bool
        Also return both ℓ_opt forms and the two means of ``l_opt_rel`` (docs/design.md):
        ``opt_num = mean |(Ψ̂_opt − Ψ̂_KKL)(x − x̂)|²``, ``opt_den = mean |Ψ̂_opt(x − x̂)|²``,
        and the gain term ``l_gain`` with ``gain_num = mean ‖∂τ̂/∂z ∂φ̂/∂y − K̂‖_F²`` (at z + e),
        ``gain_den = mean ‖K̂‖_F²``.

    Notes
    -----
    The latent ℓ_opt matches the estimate's vector field ``x̂' = ∂τ̂/∂z(z) φ̂(z, y)`` with the
    optimal filter's ``f(x̂) + K̂(x̂)(y − h(x̂))``, ``K̂ = P̂⁻¹CᵀR⁻¹``, to first order: in z
    about T̂(x̂) it is ψ̂ = −Ψ̂_opt ∂τ̂/∂z (every latent direction e); in y it is the
    measurement gain ``∂τ̂/∂z ∂φ̂/∂y = K̂``, imposed at the perturbed latent point
    ``z + e`` itself (x̂ = τ̂(z + e)), because under measurement noise the observer runs off the
    manifold and ∂τ̂/∂z may change fast in the transversal directions::

        ℓ_opt^lat = |(ψ̂ + Ψ̂_opt ∂τ̂/∂z) e|²
                    + w_gain · E_δy |(∂τ̂/∂z(z + e) ∂φ̂/∂y(z + e, h(x)) − K̂(x̂)) δy|²,

    δy uniform in the ball of radius ``y_radius`` of ℝ^ny, whose expectation is taken in
    closed form, ``y_radius² / (ny + 2) · ‖·‖_F²``. On the manifold of an exact immersion
    (ℓ_pde = 0 with its x-derivative) and C of full row rank the gain condition follows from
    the one in z; off it nothing else constrains it.

    ℓ_pde weighs every latent direction alike, whatever the scale of z.  The estimate sees
    the residual through τ̂: a latent drift δz moves x̂ by ∂τ̂/∂z δz, so where T̂ is nearly
    flat (‖∂τ̂/∂z‖ large) a small ℓ_pde can still mean a large error in x.
    ``l_pde_state`` is the residual in the state's units, invariant to a rescaling of z (an
    option of the training, ``w_pde_state``, beyond the paper).  The residuals themselves:
    :func:`kkl_residuals`.
    """
    r = kkl_residuals(T, tau, phi, f, h, A, C, info_inv, R_inv, x, e, l_opt=l_opt,
                      with_diagnostics=with_diagnostics, phi_jac=phi_jac, phi_jac_y=phi_jac_y,
                      pde_state=pde_state)

    def msq(v, dims=-1):
        return (v ** 2).sum(dims).mean()

    out = {"l_pde": msq(r["pde"]), "l_inv": msq(r["inv"])}
    if "pde_state" in r:
        out["l_pde_state"] = msq(r["pde_state"])
    if l_opt is None and not with_diagnostics:
        return out
    paper, latent = msq(r["paper"]), msq(r["latent"])
    if "gain" in r:
        gain_num = msq(r["gain"], (-2, -1))
        gain = gain_scale(r["gain"].shape[-1], y_radius) * gain_num
        latent = latent + w_gain * gain
    if l_opt is not None:
        out["l_opt"] = paper if l_opt == "paper" else latent
    if with_diagnostics:
        out["l_opt_paper"] = paper
        out["l_opt_latent"] = latent
        out["l_gain"] = gain
        out["gain_num"] = gain_num
        out["gain_den"] = msq(r["K"], (-2, -1))
        out["opt_num"] = paper
        out["opt_den"] = msq(r["opt_ref"])
    return out
