"""Factored Gauss–Newton Gram matrix (kkl_casadi.info_gram) against the dense Jacobian."""

import math

import numpy as np
import pytest
import torch
from torch.func import functional_call

from kkl_casadi import systems
from kkl_casadi.riccati import InfoInvNet, pdre_residual, pdre_rho, pdre_terms
from kkl_casadi.riccati import gram as info_gram
from kkl_casadi.riccati.gram import FactoredBlock, FactoredRows
from kkl_casadi.least_squares import DenseRows, ResidualBlock, lm_step

S_VDP = np.array([[2.8612, 3.5933], [3.5933, 9.5490]])
IU = torch.triu_indices(2, 2)
W = torch.tensor([1.0, math.sqrt(2.0), 1.0], dtype=torch.float64)


def _setup(anchor, seed=0, n=12, n_sup=6):
    vdp = systems.van_der_pol()
    st = vdp.to_torch()
    net = InfoInvNet(2, vdp.domain, hidden=(20, 18), ref=S_VDP if anchor else None,
                     anchor=[0.0, 0.0] if anchor else None)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():  # generic weights, all layers O(1)
            p.copy_(0.7 * torch.randn(p.shape, generator=g, dtype=torch.float64))
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in vdp.domain)
    x = lo + (hi - lo) * torch.rand(n, 2, generator=g, dtype=torch.float64)
    xs = lo + (hi - lo) * torch.rand(n_sup, 2, generator=g, dtype=torch.float64)
    Pi = net(xs).detach() + 0.3 * torch.eye(2, dtype=torch.float64)
    Q = torch.eye(2, dtype=torch.float64)
    terms = pdre_terms(st, x, torch.tensor([[0.5]], dtype=torch.float64))
    return net, st, x, xs, Pi, Q, terms


def _both(net, x, xs, Pi, Q, terms):
    fx, Ax, G = terms
    norm = Pi.square().sum((-1, -2)).sqrt()

    def fn(p, b):
        return lambda xx: functional_call(net, (p, b), (xx,))

    def res(p, b, xi, f, a, gi):
        return pdre_residual(fn(p, b), None, xi, Q, None, terms=(f, a, gi))[IU[0], IU[1]] * W

    dense = DenseRows([
        ResidualBlock(res, (x, fx, Ax, G), 0.3),
        ResidualBlock(lambda p, b, xi, t, nm: (fn(p, b)(xi) - t)[IU[0], IU[1]] * W / nm,
                      (xs, Pi, norm), 1.7)])
    fact = FactoredRows(net, [
        FactoredBlock(lambda P, Pd, a, gi: pdre_rho(P, Pd, a, gi, Q)[IU[0], IU[1]] * W,
                      x, fx, (Ax, G), 0.3),
        FactoredBlock(lambda P, Pd, t, nm: (P - t)[IU[0], IU[1]] * W / nm, xs, None,
                      (Pi, norm), 1.7)])
    return dense, fact


@pytest.mark.parametrize("min_width", [0, 16, 10**9])  # all layers factored / mixed / explicit
@pytest.mark.parametrize("anchor", [True, False])
def test_factored_gram_equals_the_dense_jacobian_product(anchor, min_width, monkeypatch):
    monkeypatch.setattr(info_gram, "_FACTOR_MIN_WIDTH", min_width)
    net, st, x, xs, Pi, Q, terms = _setup(anchor)
    dense, fact = _both(net, x, xs, Pi, Q, terms)
    named = list(net.named_parameters())
    names = [k for k, _ in named]
    params = {k: p.detach() for k, p in named}
    bufs = dict(net.named_buffers())
    ld = dense.linearize(params, bufs, names)
    lf = fact.linearize(params, bufs, names)
    assert ld.K.shape == lf.K.shape == (54, 54)  # row form: 54 rows < 495 weights
    np.testing.assert_allclose(lf.r.numpy(), ld.r.numpy(), rtol=0, atol=1e-12)
    # K = J Jᵀ and Jᵀy against the dense Jacobian itself (measured: ~1e-15 relative)
    J = torch.cat([b.jacobian(params, bufs, names) for b in dense.blocks], 0)
    K_ref = J @ J.T
    kmax = float(K_ref.abs().max())
    assert float((ld.K - K_ref).abs().max()) <= 1e-13 * kmax
    assert float((lf.K - K_ref).abs().max()) <= 1e-13 * kmax
    y = torch.randn(ld.r.numel(), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ref = J.T @ y
    assert float((lf.jt(y) - ref).abs().max()) <= 1e-13 * float(ref.abs().max())
    L = torch.linalg.cholesky(ld.K + 1e-3 * torch.eye(ld.K.shape[0], dtype=torch.float64))
    (dd, Jdd), (df, Jdf) = ld.solve(L), lf.solve(L)
    assert float((df - dd).abs().max()) <= 1e-10 * float(dd.abs().max())
    # J δ = −K y here (J δ from the dense J): K y cancels to r − λy, hence the looser bound
    assert float((Jdf - Jdd).abs().max()) <= 1e-8 * float(Jdd.abs().max())
    # the residual itself is the network's: rows from the module's own forward
    np.testing.assert_allclose(fact.values(params).numpy(), ld.r.numpy(), rtol=0, atol=1e-12)


def test_lm_steps_with_factored_rows_match_dense_rows():
    runs = []
    for kind in ("dense", "factored"):
        net, st, x, xs, Pi, Q, terms = _setup(True, seed=1)
        dense, fact = _both(net, x, xs, Pi, Q, terms)
        mu, hist = 1e-3, []
        for _ in range(5):
            out = lm_step(net, dense if kind == "dense" else fact, mu)
            assert out["accepted"]
            mu = out["mu"]
            hist.append((out["loss_before"], out["loss_after"]))
        runs.append((hist, torch.cat([p.detach().reshape(-1) for p in net.parameters()])))
    (hd, pd), (hf, pf) = runs
    # the dense LM run is a real descent: every step accepted with a lower ‖r‖², and the five
    # steps take ‖r‖² down by more than 100× (measured 9514 → 18.0)
    assert all(after < before for before, after in hd)
    assert hd[-1][1] < 0.01 * hd[0][0]
    # the factored rows follow it step by step (measured: 2e-14 / 5e-14 relative)
    np.testing.assert_allclose(np.array(hf), np.array(hd), rtol=1e-11, atol=0)
    assert float((pf - pd).abs().max()) <= 1e-11 * float(pd.abs().max())


def test_factored_rows_refuse_a_model_that_is_not_an_info_inv_mlp():
    from kkl_casadi.errors import ConfigError

    net = InfoInvNet(2, ([-1, -1], [1, 1]), hidden=(4,))
    net.mlp = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.ReLU(), torch.nn.Linear(3, 3))
    with pytest.raises(ConfigError, match="MLP layout"):
        FactoredRows(net, [])


@pytest.mark.parametrize("anchor", [True, False])
def test_matrix_free_products_equal_the_dense_jacobian(anchor):
    """``solver="cg"``: ``J d``, ``Jᵀ y`` and the mean of ``diag(J Jᵀ)`` from the factors
    against the dense per-row Jacobian of ``vmap(jacrev(·))``."""
    net, st, x, xs, Pi, Q, terms = _setup(anchor, seed=2)
    dense, fact = _both(net, x, xs, Pi, Q, terms)
    fact.solver = "cg"
    names = [k for k, _ in net.named_parameters()]
    params = {k: p.detach() for k, p in net.named_parameters()}
    bufs = dict(net.named_buffers())
    lin = fact.linearize(params, bufs, names)
    assert lin.K is None and lin.solve is None
    J = torch.cat([b.jacobian(params, bufs, names) for b in dense.blocks], 0)
    np.testing.assert_allclose(lin.r.numpy(), dense.values(params, bufs).numpy(), rtol=0,
                               atol=1e-12)
    g = torch.Generator().manual_seed(5)
    d = torch.randn(J.shape[1], generator=g, dtype=torch.float64)
    y = torch.randn(J.shape[0], generator=g, dtype=torch.float64)
    ref_jv, ref_jt = J @ d, J.T @ y
    assert float((lin.jv(d) - ref_jv).abs().max()) <= 1e-12 * float(ref_jv.abs().max())
    assert float((lin.jt(y) - ref_jt).abs().max()) <= 1e-12 * float(ref_jt.abs().max())
    scale = float(J.square().sum(1).mean())
    assert abs(lin.gram_scale - scale) <= 1e-12 * scale


def test_cg_solve_against_numpy():
    from kkl_casadi.least_squares import cg_solve

    rng = np.random.default_rng(0)
    B = rng.standard_normal((40, 25))
    M = B.T @ B + 0.1 * np.eye(25)   # SPD, condition ~10³
    b = rng.standard_normal(25)
    Mt = torch.as_tensor(M)
    x, its = cg_solve(lambda v: Mt @ v, torch.as_tensor(b), max_iter=200, rtol=1e-12)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(M, b), rtol=1e-9, atol=1e-11)
    assert its <= 60
    # truncated: the iterate after 3 products lowers the quadratic ½xᵀMx − bᵀx below 0 (its
    # value at the start) but not to the minimum
    x3, its3 = cg_solve(lambda v: Mt @ v, torch.as_tensor(b), max_iter=3, rtol=1e-12)
    q = lambda v: 0.5 * v @ M @ v - b @ v  # noqa: E731
    assert its3 == 3 and q(np.linalg.solve(M, b)) < q(x3.numpy()) < 0


def test_matrix_free_lm_steps_follow_the_cholesky_steps():
    """Solved to a tight tolerance, the CG step is the Cholesky step (the same λ); truncated
    to a few iterations it is still a descent, every step accepted."""
    runs = []
    for solver, iters, rtol in (("cholesky", 0, 0.0), ("cg", 2000, 1e-13), ("cg", 5, 1e-13)):
        net, st, x, xs, Pi, Q, terms = _setup(True, seed=1)
        _, fact = _both(net, x, xs, Pi, Q, terms)
        fact.solver = solver
        mu, hist = 1e-3, []
        for _ in range(5):
            out = lm_step(net, fact, mu, cg_iters=iters, cg_rtol=rtol)
            assert out["accepted"]
            assert ("cg_iters" in out) == (solver == "cg")
            mu = out["mu"]
            hist.append((out["loss_before"], out["loss_after"]))
        runs.append(np.array(hist))
    chol, exact, trunc = runs
    np.testing.assert_allclose(exact, chol, rtol=1e-6, atol=0)
    assert np.all(trunc[:, 1] < trunc[:, 0])
    assert trunc[-1, 1] > chol[-1, 1]   # five CG iterations per try reach less


def test_factored_rows_refuse_an_unknown_solver():
    from kkl_casadi.errors import ConfigError

    net = InfoInvNet(2, ([-1, -1], [1, 1]), hidden=(4,))
    with pytest.raises(ConfigError, match="solver must be 'cholesky' or 'cg'"):
        FactoredRows(net, [], solver="lu")

