"""Contracting latent dynamics: the NodeREN of Martinelli et al. (2023), and a fixed linear one.

NodeREN (continuous-time recurrent equilibrium network)::

    φ̂(z, y) = A z + B₁ w + B₂ y + b_x,
    w       = σ(C₁ z + D₁₁ w + D₁₂ y + b_v),     σ = tanh (slope in [0, 1]),

with D₁₁ strictly lower triangular, so ``w`` is computed explicitly, one entry after the other.

Unconstrained parametrisation (Martinelli et al. 2023, technical report, Thm 3). From free
matrices P* (nz×nz), X (n×n, n = nz + nq), Y₁ (nz×nz), U (nz×nq) and ε > 0, α = 2·rate::

    P   = ½ P* P*ᵀ + ε I,        H = X Xᵀ + ε I = [[H₁₁, H₁₂], [H₁₂ᵀ, H₂₂]],
    Y   = −½ (H₁₁ + α P + Y₁ − Y₁ᵀ),   Λ = ½ diag(H₂₂),
    A   = P⁻¹ Y,   D₁₁ = −Λ⁻¹ tril(H₂₂, −1),   C₁ = Λ⁻¹ Uᵀ,   B₁ = P⁻¹ (−H₁₂ − U).

**Certified rate (derivation).** Along any (z, y), ∂φ̂/∂z = J = A + B₁ ∂w/∂z with
δw = Σ δv, δv = C₁ δz + D₁₁ δw, Σ = diag(σ'(v)) ∈ [0, 1]; hence δwᵢ (δvᵢ − δwᵢ) =
sᵢ(1 − sᵢ) δvᵢ² ≥ 0 and, for the diagonal Λ ≻ 0, 2 δwᵀ Λ (δv − δw) ≥ 0. With V = δzᵀ P δz,

    δzᵀ (P J + Jᵀ P + α P) δz  ≤  δzᵀ (P J + Jᵀ P + α P) δz + 2 δwᵀ Λ (C₁ δz + D₁₁ δw − δw)
                               =  [δz; δw]ᵀ M [δz; δw],

    M = [[PA + AᵀP + αP, PB₁ + C₁ᵀΛ], [B₁ᵀP + ΛC₁, ΛD₁₁ + D₁₁ᵀΛ − 2Λ]].

The construction gives PA + AᵀP = Y + Yᵀ = −H₁₁ − αP, PB₁ + C₁ᵀΛ = −H₁₂ and
2Λ − ΛD₁₁ − D₁₁ᵀΛ = H₂₂, i.e. M = −H ⪯ −ε I. Therefore, for every parameter value and every
(z, y),

    P J + Jᵀ P + 2·rate·P ⪯ −ε I                       (eq:contraction_latent_dynamics)

with α = 2·rate: the paper's Assumption 1 holds with its ε equal to 2·rate·λ_min(P) + ε, and two
latent trajectories driven by the same y satisfy |z_a(t) − z_b(t)|_P ≤ e^{−rate·t} |z_a(0) −
z_b(0)|_P (V̇ ≤ −2·rate·V, the inequality holds for the Jacobian at every point of the segment).
D₁₂, B₂ and the biases do not enter J, so the measurement injection (through the
nonlinearity, D₁₂, or affine, D₁₂ = 0) does not change the certificate.

The derived matrices are recomputed from the parameters at every call of :meth:`NodeREN.forward`
(no cache to refresh after an optimiser step or a ``load_state_dict``); code that evaluates φ̂
many times with fixed parameters calls :meth:`NodeREN.matrices` once and then
:meth:`NodeREN.apply`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..errors import ConfigError, DataError

Tensor = torch.Tensor

__all__ = [
    "LinearLatent",
    "NodeREN",
    "block_diagonal_from_poles",
    "contraction_margin",
    "hurwitz_poles",
    "ren_apply",
    "ren_matrices",
]


def _check_dim(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ConfigError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_positive(name: str, value, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"{name} must be finite and {bound}, got {value!r}")
    return v


def ren_matrices(Pstar: Tensor, X: Tensor, Y1: Tensor, U: Tensor, *, rate: float | Tensor,
                 eps: float) -> dict[str, Tensor]:
    """Derived NodeREN matrices (Martinelli et al. 2023, Thm 3), batched over leading dims.

    Parameters
    ----------
    Pstar : Tensor ``(..., nz, nz)``
    X : Tensor ``(..., nz + nq, nz + nq)``
    Y1 : Tensor ``(..., nz, nz)``
    U : Tensor ``(..., nz, nq)``
    rate : float or Tensor broadcastable to the batch
        Certified contraction rate; α = 2·rate enters ``Y = −½(H₁₁ + αP + Y₁ − Y₁ᵀ)``.
    eps : float
        ε in ``P = ½P*P*ᵀ + εI`` and ``H = XXᵀ + εI``.

    Returns
    -------
    dict with ``P (nz,nz)``, ``A (nz,nz)``, ``B1 (nz,nq)``, ``C1 (nq,nz)``, ``D11 (nq,nq)``,
    ``Lam (nq,)`` (leading batch dims kept). They satisfy
    ``P J + JᵀP + 2·rate·P ⪯ −εI`` for every Jacobian J of the network (module docstring).
    """
    nz = Pstar.shape[-1]
    n = X.shape[-1]
    eye_z = torch.eye(nz, dtype=Pstar.dtype, device=Pstar.device)
    eye_n = torch.eye(n, dtype=X.dtype, device=X.device)
    P = 0.5 * Pstar @ Pstar.transpose(-1, -2) + eps * eye_z
    H = X @ X.transpose(-1, -2) + eps * eye_n
    H11 = H[..., :nz, :nz]
    H12 = H[..., :nz, nz:]
    H22 = H[..., nz:, nz:]
    if isinstance(rate, Tensor):
        alpha = (2.0 * rate)[..., None, None]
    else:
        alpha = 2.0 * float(rate)
    Y = -0.5 * (H11 + alpha * P + Y1 - Y1.transpose(-1, -2))
    lam = 0.5 * torch.diagonal(H22, dim1=-2, dim2=-1)
    # P⁻¹ [Y, −H₁₂ − U] in one solve
    sol = torch.linalg.solve(P, torch.cat([Y, -H12 - U], dim=-1))
    A = sol[..., :, :nz]
    B1 = sol[..., :, nz:]
    C1 = U.transpose(-1, -2) / lam[..., :, None]
    D11 = -torch.tril(H22, diagonal=-1) / lam[..., :, None]
    return {"P": P, "A": A, "B1": B1, "C1": C1, "D11": D11, "Lam": lam}


def _bmv(M: Tensor, v: Tensor) -> Tensor:
    """(..., r, c) @ (..., c) -> (..., r) with broadcasting."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _forward_substitution(v0: Tensor, D11: Tensor) -> Tensor:
    """Solve ``w = tanh(v0 + D₁₁ w)`` (D₁₁ strictly lower triangular) neuron by neuron."""
    nq = v0.shape[-1]
    ws: list[Tensor] = []
    acc = v0
    for i in range(nq):
        wi = torch.tanh(acc[..., i])
        ws.append(wi)
        if i + 1 < nq:
            acc = acc + wi.unsqueeze(-1) * D11[..., :, i]
    return torch.stack(ws, dim=-1)


def _unit_lower_solve(M: Tensor, rhs: Tensor) -> Tensor:
    """``M⁻¹ rhs`` for unit lower-triangular ``M (..., n, n)``, ``rhs (..., n, k)``, broadcast."""
    batch = torch.broadcast_shapes(M.shape[:-2], rhs.shape[:-2])
    return torch.linalg.solve_triangular(M.expand(*batch, *M.shape[-2:]),
                                         rhs.expand(*batch, *rhs.shape[-2:]),
                                         upper=False, unitriangular=True)


def ren_apply(mats: dict[str, Tensor], z: Tensor, y: Tensor | None = None,
              B2: Tensor | None = None, D12: Tensor | None = None,
              bx: Tensor | None = None, bv: Tensor | None = None, *,
              return_jac: bool = False, jac_y: bool = False, implicit_grad: bool = False):
    """Evaluate ``φ̂(z, y) = A z + B₁ w + B₂ y + b_x``, ``w = tanh(C₁ z + D₁₁ w + D₁₂ y + b_v)``.

    ``w`` is solved exactly by forward substitution (D₁₁ strictly lower triangular): after
    ``w_i`` is known its contribution ``D₁₁[:, i] w_i`` is added to the pre-activations of the
    later neurons, one vector operation per neuron. All arguments broadcast over leading
    dimensions; ``None`` means the term is absent.

    With ``return_jac`` also the Jacobian ``∂φ̂/∂z`` ``(..., nz, nz)`` in closed form: from
    ``dw = Σ (C₁ dz + D₁₁ dw)``, ``Σ = diag(1 − w²)``,

    .. math::  ∂φ̂/∂z = A + B₁ (I − Σ D₁₁)^{-1} Σ C₁ ,

    a unit lower-triangular solve (no per-direction autograd pass through the neuron loop).
    With ``return_jac`` and ``jac_y`` also ``∂φ̂/∂y = B₂ + B₁ (I − Σ D₁₁)^{-1} Σ D₁₂``
    ``(..., nz, ny)`` (just ``B₂`` for the affine injection, D₁₂ absent).

    With ``implicit_grad`` the neuron loop runs without autograd and ``w`` gets its gradient
    from the implicit function theorem instead, ``dw = (I − Σ D₁₁)⁻¹ Σ (dv₀ + dD₁₁ w)``, via
    ``w = w* + (I − ΣD₁₁)⁻¹ Σ (v(w*) − v(w*)|detached)`` (a correction that is exactly zero in
    value). Values and **first** derivatives (in z, y and the parameters) are exact; second
    derivatives of ``w`` are not, so use it only where ``w`` is differentiated once — the
    stage-2 loss, where ∂φ̂/∂z comes from ``return_jac`` and is then differentiated in the
    parameters (checked against the plain loop in tests/test_kkl_noderen.py).
    """
    A, B1, C1, D11 = mats["A"], mats["B1"], mats["C1"], mats["D11"]
    v0 = _bmv(C1, z)
    if bv is not None:
        v0 = v0 + bv
    if D12 is not None and y is not None:
        v0 = v0 + _bmv(D12, y)
    nq = C1.shape[-2]
    if implicit_grad and torch.is_grad_enabled():
        with torch.no_grad():
            w_star = _forward_substitution(v0, D11)
        v = v0 + _bmv(D11, w_star)
        sig = 1.0 - w_star * w_star
        M = torch.eye(nq, dtype=w_star.dtype, device=w_star.device) - sig.unsqueeze(-1) * D11
        w = w_star + _unit_lower_solve(M.detach(),
                                       (sig * (v - v.detach())).unsqueeze(-1)).squeeze(-1)
    else:
        w = _forward_substitution(v0, D11)
    out = _bmv(A, z) + _bmv(B1, w)
    if B2 is not None and y is not None:
        out = out + _bmv(B2, y)
    if bx is not None:
        out = out + bx
    if not return_jac:
        return out
    sig = 1.0 - w * w                                      # tanh'(v), (..., nq)
    eye = torch.eye(nq, dtype=w.dtype, device=w.device)
    M = eye - sig.unsqueeze(-1) * D11                      # I − Σ D₁₁, unit lower triangular
    dw = _unit_lower_solve(M, sig.unsqueeze(-1) * C1)      # (I − ΣD₁₁)⁻¹ Σ C₁
    if not jac_y:
        return out, A + B1 @ dw
    if y is None or B2 is None:
        raise ConfigError("jac_y needs y and B2")
    Jy = B2.expand(*out.shape[:-1], *B2.shape)
    if D12 is not None:
        Jy = Jy + B1 @ _unit_lower_solve(M, sig.unsqueeze(-1) * D12)
    return out, A + B1 @ dw, Jy


class NodeREN(nn.Module):
    r"""Contracting NodeREN latent dynamics ``ż = φ̂(z, y)`` (module docstring).

    Parameters
    ----------
    nz, ny, nq : int
        Latent, measurement and hidden (neuron) dimensions.
    rate : float
        Certified contraction rate (> 0): ``P J + JᵀP + 2·rate·P ⪯ −εI`` for all (z, y) and all
        parameter values (eq:contraction_latent_dynamics), hence
        ``|z_a(t) − z_b(t)|_P ≤ e^{−rate t}|z_a(0) − z_b(0)|_P``.
    eps : float
        ε in ``P = ½P*P*ᵀ + εI`` and ``H = XXᵀ + εI`` (strictness margin).
    affine_injection : bool
        If True, D₁₂ = 0: y enters through B₂ only (affine in y). If False, y also goes through
        the nonlinearity (D₁₂ free), as in the authors' code.
    init_scale : float
        Scale of the random initial values (P* starts at √2·I, i.e. P ≈ I).
    generator : torch.Generator, optional
        Source of the random initialisation (seeded by the caller; default: torch's global
        RNG, as ``nn.Linear``).
    dtype : torch.dtype, optional
        Default: ``torch.get_default_dtype()``, as ``nn.Linear``.
    """

    def __init__(self, nz: int, ny: int, nq: int, *, rate: float, eps: float = 1e-3,
                 affine_injection: bool = True, init_scale: float = 0.5,
                 generator: torch.Generator | None = None, dtype: torch.dtype | None = None):
        super().__init__()
        dtype = torch.get_default_dtype() if dtype is None else dtype
        self.nz = _check_dim("nz", nz)
        self.ny = _check_dim("ny", ny)
        self.nq = _check_dim("nq", nq)
        self.eps = _check_positive("eps", eps)
        rate = _check_positive("rate", rate)
        init_scale = _check_positive("init_scale", init_scale, allow_zero=True)
        self.affine_injection = bool(affine_injection)
        n = self.nz + self.nq
        g = generator

        def rnd(*shape, std):
            return torch.randn(*shape, generator=g, dtype=dtype) * std

        self.register_buffer("rate", torch.tensor(rate, dtype=dtype))
        self.Pstar = nn.Parameter(math.sqrt(2.0) * torch.eye(self.nz, dtype=dtype)
                                  + rnd(self.nz, self.nz, std=0.1 * init_scale / math.sqrt(nz)))
        self.X = nn.Parameter(rnd(n, n, std=init_scale / math.sqrt(n)))
        self.Y1 = nn.Parameter(rnd(self.nz, self.nz, std=init_scale / math.sqrt(nz)))
        self.U = nn.Parameter(rnd(self.nz, self.nq, std=init_scale / math.sqrt(n)))
        self.B2 = nn.Parameter(rnd(self.nz, self.ny, std=1.0 / math.sqrt(ny)))
        if self.affine_injection:
            self.register_parameter("D12", None)
        else:
            self.D12 = nn.Parameter(rnd(self.nq, self.ny, std=init_scale / math.sqrt(ny)))
        self.bx = nn.Parameter(torch.zeros(self.nz, dtype=dtype))
        self.bv = nn.Parameter(torch.zeros(self.nq, dtype=dtype))

    def matrices(self) -> dict[str, Tensor]:
        """Derived matrices (P, A, B1, C1, D11, Lam) plus B2, D12, bx, bv, from the parameters."""
        mats = ren_matrices(self.Pstar, self.X, self.Y1, self.U, rate=self.rate, eps=self.eps)
        mats.update(B2=self.B2, D12=self.D12, bx=self.bx, bv=self.bv)
        return mats

    @staticmethod
    def apply(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
              implicit_grad: bool = False) -> Tensor:
        """φ̂(z, y) with precomputed :meth:`matrices` (batched over leading dims).

        ``implicit_grad``: see :func:`ren_apply` (first derivatives only; training loss).
        """
        return ren_apply(mats, z, y, B2=mats["B2"], D12=mats["D12"], bx=mats["bx"],
                         bv=mats["bv"], implicit_grad=implicit_grad)

    @staticmethod
    def apply_jac(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
                  implicit_grad: bool = False) -> tuple[Tensor, Tensor]:
        """``(φ̂(z, y), ∂φ̂/∂z)`` with precomputed :meth:`matrices`; Jacobian in closed form.

        ``implicit_grad``: see :func:`ren_apply` (first derivatives only; training loss).
        """
        return ren_apply(mats, z, y, B2=mats["B2"], D12=mats["D12"], bx=mats["bx"],
                         bv=mats["bv"], return_jac=True, implicit_grad=implicit_grad)

    @staticmethod
    def apply_jac_y(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
                    implicit_grad: bool = False) -> Tensor:
        """``∂φ̂/∂y`` ``(..., nz, ny)``: ``B₂`` for the affine injection (no neuron loop), else
        ``B₂ + B₁ (I − Σ D₁₁)⁻¹ Σ D₁₂`` (:func:`ren_apply`)."""
        B2 = mats["B2"]
        if mats["D12"] is None:
            return B2.expand(*torch.broadcast_shapes(z.shape[:-1], y.shape[:-1]), *B2.shape)
        return ren_apply(mats, z, y, B2=B2, D12=mats["D12"], bx=mats["bx"], bv=mats["bv"],
                         return_jac=True, jac_y=True, implicit_grad=implicit_grad)[2]

    def forward(self, z: Tensor, y: Tensor) -> Tensor:
        """ż = φ̂(z, y); ``z (..., nz)``, ``y (..., ny)`` -> ``(..., nz)``."""
        if z.shape[-1] != self.nz or y.shape[-1] != self.ny:
            raise DataError(f"NodeREN expects z (..., {self.nz}) and y (..., {self.ny}), got "
                            f"{tuple(z.shape)} and {tuple(y.shape)}")
        return self.apply(self.matrices(), z, y)

    def certificate(self) -> tuple[Tensor, float]:
        """``(P, rate)`` with ``P ∂φ̂/∂z + ∂φ̂/∂zᵀ P ⪯ −2·rate·P − εI`` for all (z, y)."""
        with torch.no_grad():
            P = ren_matrices(self.Pstar, self.X, self.Y1, self.U, rate=self.rate,
                             eps=self.eps)["P"]
        return P.detach().clone(), float(self.rate)

    def architecture(self) -> dict:
        return {"type": "noderen", "nz": self.nz, "ny": self.ny, "nq": self.nq,
                "rate": float(self.rate), "eps": self.eps,
                "affine_injection": self.affine_injection}


# ---------------------------------------------------------------------------------------------
# fixed linear latent dynamics (heuristic KKL baseline)

def hurwitz_poles(kind: str, n: int, scale: float = 1.0) -> np.ndarray:
    """Poles of an order-``n`` analog prototype, multiplied by ``scale`` (rad/s).

    ``kind``: ``"bessel"`` (scipy ``besselap``, phase-normalised) or ``"butterworth"``
    (``buttap``, unit circle).
    """
    from scipy import signal

    n = _check_dim("n", n)
    scale = _check_positive("pole scale", scale)
    if kind == "bessel":
        _, p, _ = signal.besselap(n)
    elif kind == "butterworth":
        _, p, _ = signal.buttap(n)
    else:
        raise ConfigError(f"unknown pole family {kind!r}; use 'bessel', 'butterworth' or a "
                          "list of poles")
    return np.asarray(p) * scale


def block_diagonal_from_poles(poles: Sequence[complex], ny: int) -> tuple[np.ndarray, np.ndarray]:
    """Real block-diagonal Hurwitz ``D`` with the given poles, and an input matrix ``F``.

    A real pole a gives the block [a]; a conjugate pair a ± ib gives [[a, b], [−b, a]]. Each
    block is normal, so ``D + Dᵀ ⪯ 2·max Re(p)·I`` (P = I certifies rate = −max Re p). ``F``
    has a 1 in the last row of each block, in every column (controllable pair (D, F[:, j])).
    """
    p = np.asarray(poles, dtype=complex).ravel()
    if p.size == 0 or np.any(~np.isfinite(p)) or np.any(p.real >= 0):
        raise ConfigError(f"poles must be finite with negative real part, got {p.tolist()}")
    blocks: list[np.ndarray] = []
    used = np.zeros(p.size, bool)
    for i, pi in enumerate(p):
        if used[i]:
            continue
        used[i] = True
        if abs(pi.imag) <= 1e-12 * max(1.0, abs(pi)):
            blocks.append(np.array([[pi.real]]))
            continue
        j = next((k for k in range(p.size) if not used[k] and abs(p[k] - np.conj(pi))
                  <= 1e-9 * max(1.0, abs(pi))), None)
        if j is None:
            raise ConfigError(f"complex pole {pi} has no conjugate partner in {p.tolist()}")
        used[j] = True
        a, b = pi.real, abs(pi.imag)
        blocks.append(np.array([[a, b], [-b, a]]))
    nz = sum(b.shape[0] for b in blocks)
    D = np.zeros((nz, nz))
    F = np.zeros((nz, ny))
    k = 0
    for b in blocks:
        m = b.shape[0]
        D[k:k + m, k:k + m] = b
        F[k + m - 1, :] = 1.0
        k += m
    return D, F


class LinearLatent(nn.Module):
    """Fixed Hurwitz linear latent dynamics ``φ(z, y) = D z + F y`` (heuristic KKL).

    Parameters
    ----------
    nz, ny : int
    nu : int, optional
        Known inputs appended to y with zero columns of F (the autonomous design applied as
        is, blind to u); the module's input size ``self.ny`` is then ``ny + nu``.
    poles : "bessel", "butterworth" or a sequence of nz poles (closed under conjugation)
    pole_scale : float
        Multiplies the prototype poles (ignored for explicit poles).
    dtype : torch.dtype, optional
        Default: ``torch.get_default_dtype()``, as ``nn.Linear``.

    The certificate is ``(I, −max Re p)``: D is block-diagonal with normal blocks.
    """

    def __init__(self, nz: int, ny: int, *, poles="bessel", pole_scale: float = 1.0,
                 dtype: torch.dtype | None = None, nu: int = 0):
        super().__init__()
        dtype = torch.get_default_dtype() if dtype is None else dtype
        self.nz = _check_dim("nz", nz)
        ny = _check_dim("ny", ny)
        nu = _check_dim("nu", nu, minimum=0)
        if isinstance(poles, str):
            p = hurwitz_poles(poles, self.nz, pole_scale)
            self.poles_spec = {"family": poles, "scale": float(pole_scale)}
        else:
            p = np.asarray(poles, dtype=complex).ravel()
            self.poles_spec = {"re": p.real.tolist(), "im": p.imag.tolist()}
        D, F = block_diagonal_from_poles(p, ny)
        if D.shape[0] != self.nz:
            raise ConfigError(f"{D.shape[0]} poles given for nz = {self.nz}")
        # known inputs enter with zero columns: the textbook design ż = Dz + Fy ignores u
        F = np.hstack([F, np.zeros((self.nz, nu))])
        self.ny = ny + nu
        self.register_buffer("D", torch.as_tensor(D, dtype=dtype))
        self.register_buffer("F", torch.as_tensor(F, dtype=dtype))
        self._rate = float(-p.real.max())

    @classmethod
    def from_matrices(cls, D, F, *, dtype: torch.dtype = torch.float64) -> LinearLatent:
        """``φ(z, y) = D z + F y`` for a given Hurwitz ``D`` (nz×nz) and ``F`` (nz×ny).

        The certificate is the Lyapunov solution ``DᵀP + PD = −I`` with
        ``rate = 1 / (2 λ_max(P))`` (then ``PD + DᵀP = −I ⪯ −2·rate·P``).
        """
        from scipy import linalg

        D = np.asarray(D, dtype=float)
        F = np.asarray(F, dtype=float)
        if D.ndim != 2 or D.shape[0] != D.shape[1] or F.ndim != 2 or F.shape[0] != D.shape[0]:
            raise ConfigError(f"D must be square and F have as many rows, got {D.shape}, "
                              f"{F.shape}")
        if np.linalg.eigvals(D).real.max() >= 0:
            raise ConfigError("D must be Hurwitz")
        obj = cls.__new__(cls)
        nn.Module.__init__(obj)
        obj.nz, obj.ny = D.shape[0], F.shape[1]
        obj.poles_spec = {"D": D.tolist(), "F": F.tolist()}
        obj.register_buffer("D", torch.as_tensor(D, dtype=dtype))
        obj.register_buffer("F", torch.as_tensor(F, dtype=dtype))
        P = linalg.solve_continuous_lyapunov(D.T, -np.eye(D.shape[0]))
        P = 0.5 * (P + P.T)
        obj._P = torch.as_tensor(P, dtype=dtype)
        obj._rate = float(1.0 / (2.0 * np.linalg.eigvalsh(P).max()))
        return obj

    def matrices(self) -> dict[str, Tensor]:
        return {"D": self.D, "F": self.F}

    @staticmethod
    def apply(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
              implicit_grad: bool = False) -> Tensor:
        return _bmv(mats["D"], z) + _bmv(mats["F"], y)

    @staticmethod
    def apply_jac(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
                  implicit_grad: bool = False) -> tuple[Tensor, Tensor]:
        """``(φ(z, y), ∂φ/∂z = D)`` (D broadcast over the batch)."""
        out = _bmv(mats["D"], z) + _bmv(mats["F"], y)
        return out, mats["D"].expand(*out.shape[:-1], *mats["D"].shape)

    @staticmethod
    def apply_jac_y(mats: dict[str, Tensor], z: Tensor, y: Tensor, *,
                    implicit_grad: bool = False) -> Tensor:
        """``∂φ/∂y = F`` broadcast over the batch."""
        F = mats["F"]
        return F.expand(*torch.broadcast_shapes(z.shape[:-1], y.shape[:-1]), *F.shape)

    def forward(self, z: Tensor, y: Tensor) -> Tensor:
        if z.shape[-1] != self.nz or y.shape[-1] != self.ny:
            raise DataError(f"LinearLatent expects z (..., {self.nz}) and y (..., {self.ny}), "
                            f"got {tuple(z.shape)} and {tuple(y.shape)}")
        return self.apply(self.matrices(), z, y)

    def certificate(self) -> tuple[Tensor, float]:
        P = getattr(self, "_P", None)
        if P is None:
            P = torch.eye(self.nz, dtype=self.D.dtype, device=self.D.device)
        return P.to(self.D), self._rate

    def architecture(self) -> dict:
        return {"type": "linear", "nz": self.nz, "ny": self.ny, "poles": self.poles_spec}


def contraction_margin(model: nn.Module, z: Tensor, y: Tensor, *, reduce: bool = True):
    """Largest eigenvalue of ``P J + JᵀP + 2·rate·P`` at sampled points, ``J = ∂φ̂/∂z(z, y)``.

    Parameters
    ----------
    model : NodeREN or LinearLatent (anything with ``certificate()`` and ``forward(z, y)``)
    z : Tensor ``(B, nz)``; y : Tensor ``(B, ny)``
    reduce : bool
        True: return the max over the samples (float); False: Tensor ``(B,)``.

    A contracting model certified by ``(P, rate)`` gives values ≤ 0 (≤ −ε for a NodeREN),
    up to round-off. J is taken by ``torch.func.jacrev`` (vmapped), independently of the
    construction.
    """
    from torch.func import jacrev, vmap

    if z.ndim != 2 or y.ndim != 2 or z.shape[0] != y.shape[0]:
        raise DataError("contraction_margin expects z (B, nz) and y (B, ny)")
    P, rate = model.certificate()
    mats = model.matrices()
    J = vmap(jacrev(lambda zz, yy: model.apply(mats, zz, yy)))(z, y).detach()
    P = P.to(J)
    M = P @ J + J.transpose(-1, -2) @ P + 2.0 * rate * P
    lam = torch.linalg.eigvalsh(0.5 * (M + M.transpose(-1, -2)))[..., -1]
    return float(lam.max()) if reduce else lam
