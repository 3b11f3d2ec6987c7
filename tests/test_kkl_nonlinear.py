"""The method judged on a nonlinear plant (issue 39): Prop. 2 checked by the observer's own
motion, and a learned Van der Pol observer judged by its error dynamics, with the ablations that
must fail.

**Prop. 2** (eq:dyn_obs_exact_e).  For a triple (φ, T, τ) with the PDE eq:PDE and τ∘T = id, the
estimate ``x̂ = τ(z)`` of the observer ``ż = φ(z, y)`` moves as

    ẋ̂ = f(x̂) + Ψ(x̂)(x − x̂) + R,   |R| ≤ c₁|e|² + c₂|z − T(x̂)| + c₃|z − T(x̂)|²,

so, on the manifold ``z = T(x̂)``, ``d/dt(x̂ − x) = (A(x̂) − Ψ(x̂))(x̂ − x) + O(|x̂ − x|²)``
(the correction alone is ``−Ψ(x̂)(x̂ − x)``; the plant's own ``f(x̂) − f(x)`` comes on top).  The
tests below compute ẋ̂ without the formula: τ along a few RK4 steps of φ (a fourth-order central
difference in time), and compare it with :meth:`KKLObserver.psi_kkl` for shrinking offsets:

* an *exact* triple on Van der Pol (hand-made T: ℝ² → ℝ³, an exact left inverse τ with a
  transversal direction, φ satisfying the PDE by construction): the discrepancy falls as δ²,
  and Ψ equals its closed form ``K(x̂)C`` (derived below);
* the library's own networks (ScaledMLP T̂, τ̂, NodeREN φ̂, untrained): no R1 to lean on, so the
  identity checked is the one their Ψ̂ is the derivative of (see
  :func:`_library_discrepancy`);
* the check can fail: with the sign of the second-order term ``∂²τ̂/∂z²·φ̂`` of Ψ flipped (in
  both) and with a latent offset transversal to the manifold (the exact triple; Prop. 2's
  ``c₂|z − T(x̂)|`` term) the discrepancy stays first order.

**Van der Pol quality.**  Stage 1 is the committed ``tests/data/vdp_info_inv.pt`` (P̂⁻¹ of
``systems.van_der_pol()``, Q = R = 1; remade by
``benchmarks/experiments/ablate_nonlinear_quality.py --make-stage1``: the smoke preset with 200
epochs on 8192 points and 1500 L-BFGS evaluations; held-out PDRE residual 0.031 relative,
P̂⁻¹(0) the ARE solution).  Stage 2 (``kkl_opt_latent``, smoke architecture, 400 Adam steps and
20 Levenberg–Marquardt steps, half the samples on trajectories) is trained in the test and judged
by an independent criterion: from 64 states on the limit cycle and initial errors of norm 0.05,
the error response of the KKL observer (``τ̂(z(t)) − τ̂(z_ref(t))``, ``z_ref`` started at T̂(x₀),
which removes the observer's bias) against that of the optimal-gain observer ``x̂' = f(x̂) +
P̂⁻¹CᵀR⁻¹(y − h(x̂))`` (pgain) over 6 s, both integrated here (RK4, exact y(t)):

    E = Σ|e_kkl(t) − e_pgain(t)|² / Σ|e_pgain(t)|².

Also ``G = mean‖Ψ̂_KKL − P̂⁻¹CᵀR⁻¹C‖²_F / mean‖P̂⁻¹CᵀR⁻¹C‖²_F`` at 64 points of the cycle.

Measured (CPU, float64, one thread, stage-2 seeds 0/1/2/3; the test runs seed 0; the table is
what ``benchmarks/experiments/ablate_nonlinear_quality.py`` prints):

=========================  ===============================  ===============================
training                   E                                G
=========================  ===============================  ===============================
as the library trains      0.016 / 0.013 / 0.010 / 0.017    0.006 / 0.010 / 0.021 / 0.013
(a) w_opt = 0              0.50 / 0.36 / 0.53 / 1.30        46 / 10 / 21 / 216
(b) ℓ_opt gain term only   0.98 / 0.14 / 0.36 / 0.42        0.051 / 0.060 / 0.046 / 0.057
(c) Hessian term flipped   0.088 / 0.14 / 0.18 / 0.11       0.18 / 0.36 / 0.20 / 0.42
=========================  ===============================  ===============================

The bound E < 0.04 leaves the trained observer a margin of at least 2.3× over the four seeds
and is failed by every ablation of every seed, by at least 2.2× (the Hessian flip of seed 0).
G < 0.04 holds for the trained observer (margin 1.9×) and is failed by (a) and (c) by 4× and
more; (b) misses it only narrowly (by 1.1× to 1.5×), so the test asserts G for (a) and (c)
only: the measurement-gain term alone almost fixes Ψ̂ on the manifold (for an exact immersion
Ψ = ∂τ/∂z ∂φ/∂y C), but not the transversal latent directions into which the error runs —
the dynamic criterion E sees that, by 3.5× to 25×.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import linalg
from torch import nn
from torch.func import jacrev, jvp, vmap

import kkl_casadi.kkl.losses as kkl_losses_mod
import kkl_casadi.kkl.polish as kkl_polish_mod
from kkl_casadi import systems
from kkl_casadi.kkl import PRESETS, KKLModel, KKLObserver, build_model, train_observer
from kkl_casadi.riccati import load_info_inv
from kkl_casadi.sampling import uniform_points

D64 = torch.float64
DATA = Path(__file__).resolve().parent / "data" / "vdp_info_inv.pt"


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors on a shared 2-core machine: one intra-op thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------------------------
# Van der Pol written out here (the library's A, C come from CasADi: an independent pair)

def vdp_f(x):
    x1, x2 = x[..., 0], x[..., 1]
    return torch.stack([x2, (1 - x1 ** 2) * x2 - x1], -1)


def vdp_A(x):
    x1, x2 = x[..., 0], x[..., 1]
    one, zero = torch.ones_like(x1), torch.zeros_like(x1)
    return torch.stack([torch.stack([zero, one], -1),
                        torch.stack([-2 * x1 * x2 - 1, 1 - x1 ** 2], -1)], -2)


def vdp_h(x):
    return x[..., :1]


def rk4(fun, s, dt):
    """One RK4 step of ``s' = fun(s)``, ``s`` a tensor or a tuple of tensors."""
    if isinstance(s, tuple):
        def add(a, h, b):
            return tuple(ai + h * bi for ai, bi in zip(a, b))
        k1 = fun(s)
        k2 = fun(add(s, dt / 2, k1))
        k3 = fun(add(s, dt / 2, k2))
        k4 = fun(add(s, dt, k3))
        return tuple(a + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                     for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4))
    k1 = fun(s)
    k2 = fun(s + dt / 2 * k1)
    k3 = fun(s + dt / 2 * k2)
    k4 = fun(s + dt * k3)
    return s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def estimate_velocity(tau, phi, z, y, s=1e-3):
    """``d/dt τ(z(t))`` at t = 0 along ``ż = φ(z, y)`` (y held): τ at one RK4 step of
    ±s, ±2s, fourth-order central difference (no derivative of τ or φ is taken)."""
    def at(h):
        return tau(rk4(lambda w: phi(w, y), z, h))
    return (-at(2 * s) + 8 * at(s) - 8 * at(-s) + at(-2 * s)) / (12 * s)


def orders(disc, deltas):
    """``log10`` of the drop of ``disc/δ`` over each step of ``deltas`` (one decade each):
    2 for an O(δ²) discrepancy, 0 for a first-order one."""
    r = [d / dl for d, dl in zip(disc, deltas)]
    return [math.log10(r[i] / r[i + 1]) for i in range(len(r) - 1)]


# --------------------------------------------------------------------------------------------
# the second-order term of Ψ with its sign flipped (used by the Prop. 2 checks and ablation (c))

def flip_hessian_term(monkeypatch, calls=None):
    """Make ``losses.psi_latent`` return ``−A ∂τ̂/∂z + ∂τ̂/∂z ∂φ̂/∂z − ∂²τ̂/∂z²·φ̂`` (the last
    sign flipped): every user of it (Ψ̂_KKL, ℓ_opt, the LM rows) sees the flipped form."""
    orig = kkl_losses_mod.psi_latent

    def flipped(T, tau, phi, A, h, xhat, *, return_parts=False, phi_jac=None):
        psi, parts = orig(T, tau, phi, A, h, xhat, return_parts=True, phi_jac=phi_jac)
        z0, Jtau = parts["z0"], parts["Jtau"]
        y0 = h(xhat)
        Jphi = (phi_jac(z0, y0)[1] if phi_jac is not None
                else vmap(jacrev(phi, argnums=0))(z0, y0))
        first = -A(xhat) @ Jtau + Jtau @ Jphi
        out = first - (psi - first)
        if calls is not None:
            calls.append(1)
        return (out, parts) if return_parts else out

    monkeypatch.setattr(kkl_losses_mod, "psi_latent", flipped)


# --------------------------------------------------------------------------------------------
# 1. Prop. 2 on an exact triple

A_S, B_S = 0.4, 0.3     # S = S₂∘S₁: S₁(x) = (x₁, x₂ + a sin x₁), S₂(u) = (u₁ + b tanh u₂, u₂)
C_G = (0.3, 0.5)        # g(x) = c₁ x₁ x₂ + c₂ cos x₂, the third latent coordinate
N_T = (0.3, 0.1, -0.2)  # τ's transversal part N(s) = (n₁ s + n₂ s², n₃ s), N(0) = 0
L_T = (-1.0, -2.0, -3.0)  # φ off the manifold: + diag(L) (z − T(τ(z)))


def gain_K(x):
    """The state-dependent gain K(x) (nx × ny) of the exact triple."""
    return torch.stack([1.5 + 0.5 * torch.sin(x[..., 1]), 0.8 + 0.3 * x[..., 0]], -1)[..., None]


def s_inv(v):
    u1 = v[..., 0] - B_S * torch.tanh(v[..., 1])
    return torch.stack([u1, v[..., 1] - A_S * torch.sin(u1)], -1)


def g_map(x):
    return C_G[0] * x[..., 0] * x[..., 1] + C_G[1] * torch.cos(x[..., 1])


class ExactT(nn.Module):
    """T(x) = (S(x), g(x)): ℝ² → ℝ³, an immersion with a 2-D image (one transversal direction)."""

    n_in, n_out = 2, 3

    def __init__(self):
        super().__init__()
        self.register_buffer("one", torch.ones((), dtype=D64))   # the model's dtype

    def forward(self, x):
        u2 = x[..., 1] + A_S * torch.sin(x[..., 0])
        v1 = x[..., 0] + B_S * torch.tanh(u2)
        return torch.stack([v1, u2, g_map(x)], -1) * self.one


class ExactTau(nn.Module):
    """τ(z) = S⁻¹(z₁, z₂) + N(z₃ − g(S⁻¹(z₁, z₂))): τ(T(x)) = x exactly, and τ moves with the
    transversal coordinate (N'(0) ≠ 0) and is curved (∂²τ/∂z² ≠ 0)."""

    n_in, n_out = 3, 2

    def __init__(self):
        super().__init__()
        self.register_buffer("one", torch.ones((), dtype=D64))

    def forward(self, z):
        xs = s_inv(z[..., :2])
        s = z[..., 2] - g_map(xs)
        return xs + torch.stack([N_T[0] * s + N_T[1] * s ** 2, N_T[2] * s], -1) * self.one


class ExactPhi(nn.Module):
    """φ(z, y) = ∂T/∂x(ξ) [f(ξ) + K(ξ) σ(y − h(ξ))] + diag(L)(z − T(ξ)), ξ = τ(z),
    σ(s) = s + s²/2: on the manifold with y = h(x), φ(T(x), h(x)) = ∂T/∂x f (eq:PDE)."""

    ny = 1

    def __init__(self, T, tau):
        super().__init__()
        self.T, self.tau = T, tau
        self.register_buffer("L", torch.tensor(L_T, dtype=D64))

    def forward(self, z, y):
        xi = self.tau(z)
        r = y - vdp_h(xi)
        v = vdp_f(xi) + (gain_K(xi) @ (r + 0.5 * r ** 2)[..., None])[..., 0]
        Tx, JTv = jvp(self.T, (xi,), (v,))
        return JTv + self.L * (z - Tx)

    # the interface KKLObserver uses (NodeREN's): matrices once, then apply / apply_jac
    def matrices(self):
        return {}

    def apply(self, mats, z, y):
        return self(z, y)

    def apply_jac(self, mats, z, y):
        return self(z, y), vmap(jacrev(self.forward, argnums=0))(z, y)

    def apply_jac_y(self, mats, z, y):
        return vmap(jacrev(self.forward, argnums=1))(z, y)


def _exact_observer():
    T, tau = ExactT(), ExactTau()
    model = KKLModel(T, tau, ExactPhi(T, tau))
    return KKLObserver(model, "exact_triple", system=systems.van_der_pol())


def _points(n, seed):
    g = torch.Generator().manual_seed(seed)
    x = uniform_points(n, systems.van_der_pol().init_box, g, D64)
    u = torch.randn(n, 2, generator=g, dtype=D64)
    return x, u / u.norm(dim=-1, keepdim=True)


DELTAS = (1e-1, 1e-2, 1e-3, 1e-4)


def test_the_exact_triple_is_exact():
    """The construction itself: τ(T(x)) = x and the PDE ∂T/∂x f = φ(T(x), h(x)), to rounding."""
    obs = _exact_observer()
    m = obs.model
    x, _ = _points(32, 0)
    assert torch.allclose(m.tau(m.T(x)), x, atol=1e-13, rtol=0)
    _, JTf = jvp(m.T, (x,), (vdp_f(x),))
    assert torch.allclose(m.phi(m.T(x), vdp_h(x)), JTf, atol=1e-12, rtol=0)
    # and τ sees the transversal direction: ∂τ/∂z₃ = N'(0) on the manifold
    Jtau = vmap(jacrev(m.tau))(m.T(x))
    assert torch.allclose(Jtau[..., 2], torch.tensor([N_T[0], N_T[2]], dtype=D64).expand(32, 2),
                          atol=1e-13)


def test_psi_kkl_of_an_exact_triple_is_its_closed_form():
    """On the manifold ``ẋ̂ = ∂τ/∂z φ(T(x̂), y) = f(x̂) + K(x̂) σ(y − h(x̂))`` exactly, so its
    first-order coefficient in x − x̂ is ``Ψ(x̂) = K(x̂) σ'(0) C = K(x̂) [1 0]``."""
    obs = _exact_observer()
    x, _ = _points(16, 1)
    got = obs.psi_kkl(x).detach()
    want = torch.cat([gain_K(x), torch.zeros(16, 2, 1, dtype=D64)], -1)
    assert torch.allclose(got, want, atol=1e-10, rtol=0), float((got - want).abs().max())
    assert float(got[..., 0].abs().min()) > 0.1           # a non-trivial gain


def _exact_discrepancy(obs, deltas, *, transversal=False):
    """max over points of |(ẋ̂ − f(x̂)) − Ψ(x̂)(x − x̂)|, ẋ̂ measured along φ, and the largest
    first-order term |Ψ(x̂)(x − x̂)|, for each δ.

    On the manifold: x̂ = x + δu, z = T(x̂), y = h(x).  ``transversal``: z = T(x) + δ n
    (n ⟂ the manifold's tangent space), x̂ = τ(z)."""
    m = obs.model
    x, u = _points(8, 2)
    out, first = [], []
    for d in deltas:
        if transversal:
            JT = vmap(jacrev(m.T))(x)                          # (B, 3, 2)
            n = torch.linalg.cross(JT[..., 0], JT[..., 1])     # normal of the 2-D tangent space
            z = m.T(x) + d * n / n.norm(dim=-1, keepdim=True)
            xh = m.tau(z)
        else:
            xh = x + d * u
            z = m.T(xh)
        with torch.no_grad():
            v = estimate_velocity(m.tau, m.phi, z, vdp_h(x))
        Psi = obs.psi_kkl(xh).detach()
        pred = (Psi @ (x - xh)[..., None])[..., 0]
        out.append(float((v - vdp_f(xh) - pred).norm(dim=-1).max()))
        first.append(float(pred.norm(dim=-1).max()))
    return out, first


def test_prop2_holds_for_an_exact_triple():
    """ẋ̂ − f(x̂) = Ψ(x̂)(x − x̂) + O(δ²) on the manifold (Prop. 2 with z = T(x̂)), i.e.
    d/dt(x̂ − x) = f(x̂) − f(x) − Ψ(x̂)(x̂ − x) + O(δ²): the discrepancy / δ falls a decade per
    decade of δ, and stays far below the first-order term."""
    obs = _exact_observer()
    disc, first = _exact_discrepancy(obs, DELTAS)
    slopes = orders(disc, DELTAS)
    assert all(s > 0.8 for s in slopes), (disc, slopes)     # O(δ²): log10 drop ≈ 1 per decade
    assert disc[-1] < 1e-2 * first[-1], (disc, first)
    assert disc[0] > 1e-4, disc   # the remainder is genuinely there (σ is quadratic): not vacuous


def test_prop2_check_fails_with_the_hessian_term_flipped(monkeypatch):
    """The same check with the sign of ∂²τ/∂z²·φ flipped in Ψ: a first-order discrepancy
    (disc/δ does not fall), larger than the remainder at every δ."""
    obs = _exact_observer()
    good, _ = _exact_discrepancy(obs, DELTAS)
    calls = []
    flip_hessian_term(monkeypatch, calls)
    bad, first = _exact_discrepancy(obs, DELTAS)
    assert calls, "the flipped psi_latent was not used by KKLObserver.psi_kkl"
    slopes = orders(bad, DELTAS)
    assert all(abs(s) < 0.2 for s in slopes), (bad, slopes)
    assert bad[-1] > 100 * good[-1] and bad[-1] > 0.05 * first[-1], (bad, good, first)


def test_prop2_remainder_is_first_order_off_the_manifold():
    """A transversal latent offset (z − T(x̂) of the size of the offset, Prop. 2's
    c₂|z − T(x̂)| term): the discrepancy stays first order — what Prop. 2 promises is about
    the manifold, and the check can tell."""
    obs = _exact_observer()
    disc, _ = _exact_discrepancy(obs, DELTAS, transversal=True)
    slopes = orders(disc, DELTAS)
    assert all(abs(s) < 0.2 for s in slopes), (disc, slopes)


# --------------------------------------------------------------------------------------------
# 1'. Prop. 2's identity on the library's networks (no R1)

def _library_networks(seed=0):
    sysm = systems.van_der_pol()
    cfg = dict(PRESETS["smoke"], affine_injection=False)
    g = torch.Generator().manual_seed(seed)
    x = uniform_points(64, sysm.domain, g, D64)
    model = build_model(sysm.nx, sysm.ny, sysm.domain, cfg, "noderen", g, x_ref=x)
    with torch.no_grad():   # away from the initial values: curvature in φ̂ and τ̂
        for p in list(model.phi.parameters()) + list(model.T.parameters()) + \
                list(model.tau.parameters()):
            p.add_(0.3 * torch.randn(p.shape, generator=g, dtype=D64))
    return KKLObserver(model, "kkl_opt_latent", system=sysm)


def _library_discrepancy(obs, deltas):
    """|LHS − (−Ψ̂(ξ) δu)| with, y = h(ξ) held and G = d/dt τ̂ along φ̂ (measured),

        LHS = G(T̂(ξ + δu)) − G(T̂(ξ)) − A(ξ) [τ̂(T̂(ξ + δu)) − τ̂(T̂(ξ))].

    For an exact triple (T̂ solves eq:PDE, τ̂∘T̂ = id) this is Prop. 2 at the true state ξ and
    the estimate x̂ = ξ + δu, ``d/dt(x̂ − x) − A(x)(x̂ − x) = −Ψ(x)(x̂ − x) + O(δ²)``; for any
    networks, −Ψ̂ δu is its first-order term by the definition of ψ̂ (the derivative of the
    estimate velocity G in z on the manifold, minus A ∂τ̂/∂z), so the remainder is O(δ²)
    whatever R1 — a check of psi_kkl, the NodeREN's closed-form Jacobian included."""
    m = obs.model
    mats = m.phi.matrices()

    def phi(z, y):
        return m.phi.apply(mats, z, y)

    x, u = _points(8, 3)
    y = vdp_h(x)
    with torch.no_grad():
        z0 = m.T(x)
        G0, x0 = estimate_velocity(m.tau, phi, z0, y), m.tau(z0)
    Psi = obs.psi_kkl(x).detach()
    out, first = [], []
    for d in deltas:
        with torch.no_grad():
            z1 = m.T(x + d * u)
            G1, x1 = estimate_velocity(m.tau, phi, z1, y), m.tau(z1)
        lhs = G1 - G0 - (vdp_A(x) @ (x1 - x0)[..., None])[..., 0]
        pred = -(Psi @ (d * u)[..., None])[..., 0]
        out.append(float((lhs - pred).norm(dim=-1).max()))
        first.append(float(pred.norm(dim=-1).max()))
    return out, first


def test_prop2_holds_for_the_library_networks():
    obs = _library_networks()
    disc, first = _library_discrepancy(obs, DELTAS)
    slopes = orders(disc, DELTAS)
    assert all(s > 0.8 for s in slopes), (disc, slopes)
    assert disc[-1] < 1e-2 * first[-1], (disc, first)


def test_prop2_check_of_the_library_networks_fails_with_the_hessian_term_flipped(monkeypatch):
    obs = _library_networks()
    good, _ = _library_discrepancy(obs, DELTAS)
    calls = []
    flip_hessian_term(monkeypatch, calls)
    bad, first = _library_discrepancy(obs, DELTAS)
    assert calls
    slopes = orders(bad, DELTAS)
    assert all(abs(s) < 0.2 for s in slopes), (bad, slopes)
    assert bad[-1] > 100 * good[-1] and bad[-1] > 0.05 * first[-1], (bad, good, first)


# --------------------------------------------------------------------------------------------
# 2. Van der Pol: a trained observer judged by its error dynamics, and three ablations

Q_W, R_W = 1.0, 1.0
STAGE2 = {"iters": 400, "val_every": 400, "ckpt_every": 400, "lr": 1e-2, "lm_steps": 20,
          "lm_points": 100, "lm_chunk": 20, "traj_fraction": 0.5}
E_BOUND = 0.04     # error-response mismatch against the pgain observer
G_BOUND = 0.04     # Ψ̂_KKL against P̂⁻¹CᵀR⁻¹C on the limit cycle
CASES = ("trained", "no_l_opt", "gain_term_only", "hessian_flipped")


@pytest.fixture(scope="module")
def vdp_info():
    sysm = systems.van_der_pol()
    info = load_info_inv(DATA, system=sysm)
    return sysm, info


def test_committed_stage1_network_is_the_vdp_one(vdp_info):
    """The data file holds the Van der Pol P̂⁻¹ (load_info_inv checks the fingerprint): P̂⁻¹(0)
    is the filter ARE solution of the linearisation (scipy), and P̂⁻¹ is positive definite on
    the limit cycle."""
    sysm, info = vdp_info
    S = linalg.solve_continuous_are(np.array([[0.0, 1.0], [-1.0, 1.0]]).T,
                                    np.array([[1.0], [0.0]]), Q_W * np.eye(2), R_W * np.eye(1))
    with torch.no_grad():
        P0 = info(torch.zeros(1, 2, dtype=D64))[0].numpy()
        Pc = info(limit_cycle(64, torch.Generator().manual_seed(0)))
    assert np.allclose(P0, S, rtol=1e-8, atol=1e-8), (P0, S)
    assert float(torch.linalg.eigvalsh(Pc).min()) > 1e-3


def limit_cycle(n, gen, dt=0.01):
    """``n`` states on the Van der Pol limit cycle (20 s from (2, 0), then a 7 s window: more
    than one period)."""
    x = torch.tensor([[2.0, 0.0]], dtype=D64)
    for _ in range(2000):
        x = rk4(vdp_f, x, dt)
    pts = []
    for _ in range(700):
        x = rk4(vdp_f, x, dt)
        pts.append(x)
    pts = torch.cat(pts)
    return pts[torch.randperm(pts.shape[0], generator=gen)[:n]]


def _train(case, sysm, info, monkeypatch, seed=0):
    """Stage 2 as the library trains it, or one of the ablations (the patches hold for the
    training only; the judging below uses the library as it is)."""
    options = dict(STAGE2)
    calls = []
    with monkeypatch.context() as mp:
        if case == "no_l_opt":                       # (a) ℓ_opt off
            options["w_opt"] = 0.0
        elif case == "gain_term_only":               # (b) latent ℓ_opt without (ψ̂ + Ψ̂_opt ∂τ̂/∂z) e
            orig = kkl_losses_mod.kkl_residuals

            def gain_only(*a, **k):
                out = orig(*a, **k)
                if "latent" in out:
                    out["latent"] = torch.zeros_like(out["latent"])
                    calls.append(1)
                return out

            mp.setattr(kkl_losses_mod, "kkl_residuals", gain_only)   # Adam (kkl_losses)
            mp.setattr(kkl_polish_mod, "kkl_residuals", gain_only)   # LM rows
        elif case == "hessian_flipped":              # (c) −∂²τ̂/∂z²·φ̂ in ψ̂ (ℓ_opt and LM)
            flip_hessian_term(mp, calls)
        obs, met = train_observer(sysm, info, Q_W, R_W, variant="kkl_opt_latent",
                                  preset="smoke", seed=seed, progress=False, options=options)
    if case in ("gain_term_only", "hessian_flipped"):
        assert calls, f"the {case} patch was never used by the training"
    return obs, met


def gain_mismatch(obs, info, x):
    """G: mean ‖Ψ̂_KKL − P̂⁻¹CᵀR⁻¹C‖²_F / mean ‖P̂⁻¹CᵀR⁻¹C‖²_F at the points x (C = [1 0])."""
    with torch.enable_grad():
        Pk = obs.psi_kkl(x).detach()
    C = torch.tensor([[1.0, 0.0]], dtype=D64)
    with torch.no_grad():
        Po = info(x) @ C.T @ C / R_W
    return float(((Pk - Po) ** 2).sum((-1, -2)).mean() / (Po ** 2).sum((-1, -2)).mean())


def error_mismatch(obs, info, x0, amp, gen, dt=0.02, horizon=6.0):
    """E: the error response of the KKL observer from x̂₀ = x₀ + d (|d| = amp) against that of
    the pgain observer, over ``horizon`` s; all four systems (plant, pgain, KKL from T̂(x̂₀),
    KKL from T̂(x₀)) in one RK4 with the exact y(t) = h(x(t)) at every stage."""
    m = obs.model
    mats = m.phi.matrices()
    d = torch.randn(x0.shape, generator=gen, dtype=D64)
    d = amp * d / d.norm(dim=-1, keepdim=True)
    C = torch.tensor([[1.0, 0.0]], dtype=D64)

    def rhs(s):
        x, xp, z1, z0 = s
        y = vdp_h(x)
        pg = vdp_f(xp) + (info(xp) @ C.T @ ((y - vdp_h(xp)) / R_W)[..., None])[..., 0]
        return vdp_f(x), pg, m.phi.apply(mats, z1, y), m.phi.apply(mats, z0, y)

    num = den = 0.0
    with torch.no_grad():
        s = (x0, x0 + d, m.T(x0 + d), m.T(x0))
        for k in range(int(round(horizon / dt)) + 1):
            x, xp, z1, z0 = s
            e_kkl, e_pg = m.tau(z1) - m.tau(z0), xp - x
            num += float(((e_kkl - e_pg) ** 2).sum())
            den += float((e_pg ** 2).sum())
            s = rk4(rhs, s, dt)
    return num / den


@pytest.mark.parametrize("case", CASES)
def test_vdp_observer_error_dynamics_follow_the_optimal_gain(case, vdp_info, monkeypatch):
    """The trained kkl_opt_latent observer's error response follows the pgain observer's
    (E < E_BOUND) and its Ψ̂_KKL is P̂⁻¹CᵀR⁻¹C on the cycle (G < G_BOUND); each ablation fails E
    (and (a), (c) also fail G).  Values and margins: the module docstring."""
    sysm, info = vdp_info
    obs, met = _train(case, sysm, info, monkeypatch)
    gen = torch.Generator().manual_seed(100)
    E = error_mismatch(obs, info, limit_cycle(64, gen), 0.05, gen)
    G = gain_mismatch(obs, info, limit_cycle(64, torch.Generator().manual_seed(123)))
    assert math.isfinite(E) and math.isfinite(G)
    if case == "trained":
        assert E < E_BOUND, (E, G, met)
        assert G < G_BOUND, (E, G, met)
    else:
        assert E > E_BOUND, (case, E, G)
        if case != "gain_term_only":
            assert G > G_BOUND, (case, E, G)
