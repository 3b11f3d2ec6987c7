"""NodeREN: contraction by construction (eq:contraction_latent_dynamics) and the fixed linear
latent dynamics of the heuristic baseline."""

import math

import numpy as np
import pytest
import torch
from scipy import signal
from torch.func import jacrev, vmap

from kkl_casadi import NodeREN
from kkl_casadi.errors import ConfigError, DataError
from kkl_casadi.integrate import rk4_step
from kkl_casadi.kkl.noderen import LinearLatent, contraction_margin, ren_apply, ren_matrices

D64 = torch.float64


def _draw(gen, B, nz, nq, ny, lo=-3.0, hi=3.0):
    """B random parameter sets, each group scaled by its own 10^U(lo, hi) factor."""
    def s(*shape):
        scale = 10.0 ** (lo + (hi - lo) * torch.rand(B, *([1] * len(shape)), generator=gen,
                                                      dtype=D64))
        return scale * torch.randn(B, *shape, generator=gen, dtype=D64)
    n = nz + nq
    return dict(Pstar=s(nz, nz), X=s(n, n), Y1=s(nz, nz), U=s(nz, nq), B2=s(nz, ny),
                D12=s(nq, ny), bx=s(nz), bv=s(nq))


@pytest.mark.parametrize("nz,nq,ny,B", [(3, 5, 2, 10_000), (1, 1, 1, 500), (6, 2, 3, 500)])
def test_contraction_random_parameters_all_scales(nz, nq, ny, B):
    gen = torch.Generator().manual_seed(nz * 100 + nq)
    p = _draw(gen, B, nz, nq, ny)
    rate = 10.0 ** (-3 + 4 * torch.rand(B, generator=gen, dtype=D64))  # 1e-3 .. 10
    eps = 1e-3
    mats = ren_matrices(p["Pstar"], p["X"], p["Y1"], p["U"], rate=rate, eps=eps)
    # two sampled (z, y) per draw, also at large amplitudes (saturated and linear regions)
    for k in range(2):
        amp = 10.0 ** (-1 + 3 * torch.rand(B, 1, generator=gen, dtype=D64))
        z = amp * torch.randn(B, nz, generator=gen, dtype=D64)
        y = amp * torch.randn(B, ny, generator=gen, dtype=D64)

        def phi(mm, zz, yy, b2, d12, bx, bv):
            return ren_apply(mm, zz, yy, B2=b2, D12=d12, bx=bx, bv=bv)
        J = vmap(jacrev(phi, argnums=1))(mats, z, y, p["B2"], p["D12"], p["bx"], p["bv"])
        P = mats["P"]
        M = P @ J + J.transpose(-1, -2) @ P + 2 * rate[:, None, None] * P
        lam = torch.linalg.eigvalsh(0.5 * (M + M.transpose(-1, -2)))[:, -1]
        normP = torch.linalg.matrix_norm(P, ord=2)
        assert torch.all(lam <= 1e-9 * normP), float((lam / normP).max())
        # the construction's margin: M ⪯ −εI (up to round-off relative to |P||J|)
        tol = 1e-12 * normP * torch.linalg.matrix_norm(J, ord=2)
        assert torch.all(lam <= -eps + tol + 1e-12)


def test_structure_matches_lmi_blocks():
    """M = [[PA+AᵀP+2ρP, PB₁+C₁ᵀΛ], [·, ΛD₁₁+D₁₁ᵀΛ−2Λ]] equals −H exactly (Thm 3)."""
    torch.manual_seed(3)
    m = NodeREN(4, 2, 6, rate=0.3, eps=1e-2, affine_injection=False, init_scale=2.0, dtype=D64)
    with torch.no_grad():
        for prm in m.parameters():
            prm.copy_(torch.randn_like(prm))
    with torch.no_grad():
        mm = m.matrices()
    P, A, B1, C1, D11, lam = mm["P"], mm["A"], mm["B1"], mm["C1"], mm["D11"], mm["Lam"]
    L = torch.diag(lam)
    M = torch.cat([torch.cat([P @ A + A.T @ P + 0.6 * P, P @ B1 + C1.T @ L], 1),
                   torch.cat([B1.T @ P + L @ C1, L @ D11 + D11.T @ L - 2 * L], 1)], 0)
    H = m.X.detach() @ m.X.detach().T + 1e-2 * torch.eye(10, dtype=D64)
    assert torch.allclose(M, -H, atol=1e-10 * float(H.abs().max()), rtol=0)
    assert torch.all(torch.triu(D11) == 0)  # strictly lower triangular
    # w solves the implicit equation w = tanh(C₁z + D₁₁w + D₁₂y + b_v)
    z = torch.randn(7, 4, dtype=D64)
    y = torch.randn(7, 2, dtype=D64)
    with torch.no_grad():
        out = m(z, y)
    # recompute w by fixed-point-free forward substitution in numpy
    D12, bv, B2, bx = (t.detach() for t in (m.D12, m.bv, m.B2, m.bx))
    v0 = z @ C1.T + y @ D12.T + bv
    w = np.zeros((7, 6))
    for i in range(6):
        w[:, i] = np.tanh(v0[:, i].numpy() + w[:, :i] @ D11[i, :i].numpy())
    w = torch.as_tensor(w)
    resid = w - torch.tanh(z @ C1.T + w @ D11.T + y @ D12.T + bv)
    assert float(resid.abs().max()) < 1e-14
    ref = z @ A.T + w @ B1.T + y @ B2.T + bx
    assert torch.allclose(out, ref, atol=1e-12, rtol=0)


def test_trajectories_converge_at_certified_rate():
    torch.manual_seed(0)
    m = NodeREN(3, 1, 5, rate=0.7, affine_injection=False, init_scale=1.5, dtype=D64)
    P, rate = m.certificate()
    mats = m.matrices()
    dt, K = 1e-3, 4000

    def y_of(t):
        return torch.tensor([[2.0 * math.sin(1.3 * t) + 0.5 * math.cos(7.0 * t)]], dtype=D64)

    def fun(z, y):
        return m.apply(mats, z, y)
    za = torch.tensor([[3.0, -2.0, 1.0]], dtype=D64)
    zb = torch.tensor([[-1.0, 4.0, 0.5]], dtype=D64)

    def pnorm(d):
        return float(torch.sqrt(d @ P @ d.T))
    d0 = pnorm(za - zb)
    with torch.no_grad():
        for k in range(K):
            y = y_of(k * dt)
            za = rk4_step(fun, za, y, dt)
            zb = rk4_step(fun, zb, y, dt)
            if (k + 1) % 250 == 0:
                t = (k + 1) * dt
                assert pnorm(za - zb) <= math.exp(-rate * t) * d0 * (1 + 1e-8)


def test_no_stale_cache_and_state_dict_roundtrip():
    torch.manual_seed(1)
    m = NodeREN(3, 2, 4, rate=0.2, dtype=D64)
    z, y = torch.randn(5, 3, dtype=D64), torch.randn(5, 2, dtype=D64)
    before = m(z, y).detach()
    opt = torch.optim.SGD(m.parameters(), lr=0.5)
    m(z, y).pow(2).sum().backward()
    opt.step()
    after = m(z, y).detach()
    assert not torch.allclose(before, after)
    # derived matrices follow the new parameters: recompute by hand
    ref = ren_apply(ren_matrices(m.Pstar, m.X, m.Y1, m.U, rate=0.2, eps=m.eps), z, y,
                    B2=m.B2, bx=m.bx, bv=m.bv)
    assert torch.allclose(after, ref, atol=1e-13, rtol=0)
    assert contraction_margin(m, z, y) < 0
    m2 = NodeREN(3, 2, 4, rate=0.2, dtype=D64)
    m2.load_state_dict(m.state_dict())
    assert torch.allclose(m2(z, y), after, atol=0, rtol=0)
    assert float(m2.rate) == 0.2


def test_affine_injection_is_affine_in_y():
    torch.manual_seed(2)
    m = NodeREN(4, 2, 6, rate=0.1, affine_injection=True, dtype=D64)
    assert m.D12 is None
    z = torch.randn(8, 4, dtype=D64)
    y1, y2 = torch.randn(8, 2, dtype=D64), torch.randn(8, 2, dtype=D64)
    diff = m(z, y1) - m(z, y2)
    assert torch.allclose(diff, (y1 - y2) @ m.B2.T, atol=1e-13, rtol=0)
    m2 = NodeREN(4, 2, 6, rate=0.1, affine_injection=False, dtype=D64)
    diff2 = m2(z, y1) - m2(z, y2)
    assert not torch.allclose(diff2, (y1 - y2) @ m2.B2.T, atol=1e-6)


def test_batched_leading_dims_and_errors():
    m = NodeREN(2, 1, 3, rate=0.1, dtype=D64)
    z = torch.randn(4, 5, 2, dtype=D64)
    y = torch.randn(4, 5, 1, dtype=D64)
    out = m(z, y)
    assert out.shape == (4, 5, 2)
    assert torch.allclose(out[2, 3], m(z[2, 3], y[2, 3]), atol=1e-14, rtol=0)
    with pytest.raises(DataError):
        m(torch.randn(3, 3, dtype=D64), torch.randn(3, 1, dtype=D64))
    for bad in (dict(rate=0.0), dict(rate=-1.0), dict(rate=float("nan")), dict(eps=0.0)):
        kw = dict(rate=0.1) | bad
        with pytest.raises(ConfigError):
            NodeREN(2, 1, 3, **kw)
    with pytest.raises(ConfigError):
        NodeREN(0, 1, 3, rate=0.1)


@pytest.mark.parametrize("family,proto", [("bessel", signal.besselap),
                                          ("butterworth", signal.buttap)])
def test_linear_latent_poles_and_certificate(family, proto):
    lat = LinearLatent(5, 2, poles=family, pole_scale=2.0, dtype=D64)
    want = np.sort_complex(proto(5)[1] * 2.0)
    got = np.sort_complex(np.linalg.eigvals(lat.D.numpy()))
    assert np.allclose(got, want, atol=1e-12)
    z, y = torch.randn(6, 5, dtype=D64), torch.randn(6, 2, dtype=D64)
    assert contraction_margin(lat, z, y) <= 1e-12
    _, rate = lat.certificate()
    assert rate == pytest.approx(-want.real.max(), abs=1e-12)
    # (D, F[:, j]) controllable
    ctrb = np.hstack([np.linalg.matrix_power(lat.D.numpy(), k) @ lat.F.numpy()[:, :1]
                      for k in range(5)])
    assert np.linalg.matrix_rank(ctrb) == 5
    with pytest.raises(ConfigError):
        LinearLatent(2, 1, poles=[1.0, -1.0])
    with pytest.raises(ConfigError):
        LinearLatent(2, 1, poles="chebyshev")


def test_linear_latent_from_matrices_certificate():
    D = np.array([[-1.0, 5.0], [0.0, -2.0]])  # non-normal
    lat = LinearLatent.from_matrices(D, np.ones((2, 1)))
    P, rate = lat.certificate()
    M = P.numpy() @ D + D.T @ P.numpy() + 2 * rate * P.numpy()
    assert np.linalg.eigvalsh(M).max() <= 1e-12
    assert rate > 0


@pytest.mark.parametrize("affine", [True, False])
def test_closed_form_jacobian_matches_autograd(affine):
    """∂φ̂/∂z = A + B₁(I − ΣD₁₁)⁻¹ΣC₁ (ren_apply return_jac) against vmap(jacrev) of the loop."""
    gen = torch.Generator().manual_seed(11)
    B, nz, nq, ny = 400, 3, 7, 2
    p = _draw(gen, B, nz, nq, ny, lo=-2.0, hi=1.0)
    mats = ren_matrices(p["Pstar"], p["X"], p["Y1"], p["U"], rate=0.5, eps=1e-3)
    d12 = None if affine else p["D12"]
    amp = 10.0 ** (-1 + 2 * torch.rand(B, 1, generator=gen, dtype=D64))
    z = amp * torch.randn(B, nz, generator=gen, dtype=D64)
    y = torch.randn(B, ny, generator=gen, dtype=D64)

    def phi(mm, zz, yy, b2, d, bx, bv):
        return ren_apply(mm, zz, yy, B2=b2, D12=d, bx=bx, bv=bv)
    dims = (0, 0, 0, 0, None if affine else 0, 0, 0)
    J_ref = vmap(jacrev(phi, argnums=1), in_dims=dims)(mats, z, y, p["B2"], d12, p["bx"],
                                                        p["bv"])
    out, J = ren_apply(mats, z, y, B2=p["B2"], D12=d12, bx=p["bx"], bv=p["bv"],
                       return_jac=True)
    assert torch.equal(out, phi(mats, z, y, p["B2"], d12, p["bx"], p["bv"]))
    scale = torch.linalg.matrix_norm(J_ref, ord=2).clamp_min(1.0)
    err = torch.linalg.matrix_norm(J - J_ref, ord=2) / scale
    assert float(err.max()) < 1e-12


@pytest.mark.parametrize("affine", [True, False])
def test_implicit_gradient_equals_the_loop(affine):
    """implicit_grad: same values; first derivatives in z, y and every parameter (also through
    the closed-form Jacobian, as in the stage-2 loss) equal autograd through the loop."""
    m = NodeREN(4, 2, 9, rate=0.2, affine_injection=affine, init_scale=1.5, dtype=D64,
                generator=torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(6)
    z0 = 2 * torch.randn(64, 4, generator=gen, dtype=D64)
    y0 = torch.randn(64, 2, generator=gen, dtype=D64)
    wz = torch.randn(64, 4, generator=gen, dtype=D64)
    wj = torch.randn(64, 4, 4, generator=gen, dtype=D64)
    wy = torch.randn(64, 4, 2, generator=gen, dtype=D64)

    def grads(implicit):
        m.zero_grad()
        z, y = z0.clone().requires_grad_(True), y0.clone().requires_grad_(True)
        mats = m.matrices()
        phi = m.apply(mats, z, y, implicit_grad=implicit)
        phi_j, J = m.apply_jac(mats, z, y, implicit_grad=implicit)
        Jy = m.apply_jac_y(mats, z, y, implicit_grad=implicit)
        loss = (wz * phi).sum() + (wz * phi_j).sum() + (wj * J).sum() ** 2 + (wy * Jy).sum() ** 2
        loss.backward()
        gp = torch.cat([q.grad.reshape(-1) for q in m.parameters() if q.grad is not None])
        return phi.detach(), J.detach(), torch.cat([gp, z.grad.reshape(-1), y.grad.reshape(-1)])

    phi1, J1, g1 = grads(True)
    phi0, J0, g0 = grads(False)
    assert torch.equal(phi1, phi0)
    assert torch.allclose(J1, J0, rtol=0, atol=1e-14 * float(J0.abs().max()))
    assert float((g1 - g0).abs().max()) <= 1e-12 * float(g0.abs().max())


@pytest.mark.parametrize("affine", [True, False])
def test_closed_form_jacobians_equal_autograd(affine):
    """apply_jac / apply_jac_y: ∂φ̂/∂z and ∂φ̂/∂y (B₂ + B₁(I − ΣD₁₁)⁻¹ΣD₁₂) equal jacrev of the
    neuron loop; LinearLatent gives (D, F)."""
    m = NodeREN(4, 2, 9, rate=0.2, affine_injection=affine, init_scale=1.5, dtype=D64,
                generator=torch.Generator().manual_seed(3))
    gen = torch.Generator().manual_seed(4)
    z = 2 * torch.randn(32, 4, generator=gen, dtype=D64)
    y = torch.randn(32, 2, generator=gen, dtype=D64)
    mats = m.matrices()
    phi, Jz = m.apply_jac(mats, z, y)
    Jy = m.apply_jac_y(mats, z, y)
    f = lambda zz, yy: m.apply(mats, zz, yy)  # noqa: E731
    Jz_ref = vmap(jacrev(f, argnums=0))(z, y)
    Jy_ref = vmap(jacrev(f, argnums=1))(z, y)
    assert Jy.shape == (32, 4, 2)
    assert torch.allclose(Jz, Jz_ref, rtol=0, atol=1e-13)
    assert torch.allclose(Jy, Jy_ref, rtol=0, atol=1e-13)
    assert affine == torch.equal(Jy, m.B2.detach().expand(32, 4, 2))
    lat = LinearLatent(4, 2, poles="bessel", dtype=D64)
    _, D = lat.apply_jac(lat.matrices(), z, y)
    F = lat.apply_jac_y(lat.matrices(), z, y)
    assert torch.equal(D[5], lat.D) and torch.equal(F[7], lat.F)
