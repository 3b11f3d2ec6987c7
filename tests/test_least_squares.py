"""Levenberg–Marquardt steps (kkl_casadi.least_squares) against numpy / scipy references."""

import numpy as np
import pytest
import scipy.optimize
import torch
from torch import nn

from kkl_casadi.least_squares import ResidualBlock, lm_step


def _linear_problem(m, n, seed):
    rng = np.random.default_rng(seed)
    A, b = rng.standard_normal((m, n)), rng.standard_normal(m)
    model = nn.Linear(n, 1, bias=False).double()
    with torch.no_grad():
        model.weight.zero_()

    def row(p, buf, a, bi):  # r_i = a_iᵀθ − b_i, two rows of scale 1 and 1/2 per sample
        v = torch.func.functional_call(model, (p, buf), (a,))[0] - bi
        return torch.stack([v, 0.5 * v])

    return A, b, model, row


@pytest.mark.parametrize("m,n", [(5, 12), (30, 6)])  # row (dual) form and parameter form
def test_one_step_solves_a_linear_least_squares_problem(m, n):
    A, b, model, row = _linear_problem(m, n, seed=m)
    blk = ResidualBlock(row, (torch.as_tensor(A), torch.as_tensor(b)), scale=2.0)
    out = lm_step(model, [blk], mu=1e-14)
    assert out["accepted"] and out["rows"] == 2 * m
    # min-norm least-squares solution from θ = 0 (the weights 2·(1, 1/2) scale all rows alike)
    ref = np.linalg.lstsq(A, b, rcond=None)[0]
    got = model.weight.detach().numpy().ravel()
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-10)
    assert out["loss_after"] == pytest.approx(
        5.0 * np.sum((A @ ref - b) ** 2), rel=1e-8, abs=1e-18)


class _Exp(nn.Module):
    def __init__(self):
        super().__init__()
        self.theta = nn.Parameter(torch.tensor([0.5, -0.2], dtype=torch.float64))

    def forward(self, t):
        return self.theta[0] * torch.exp(self.theta[1] * t)


def test_steps_converge_to_scipy_least_squares_and_never_increase_the_loss():
    t = np.linspace(0.0, 3.0, 25)
    y = 2.0 * np.exp(-0.7 * t) + 0.05 * np.sin(7 * t)  # not an exact fit
    model = _Exp()

    def row(p, buf, ti, yi):
        return (torch.func.functional_call(model, (p, buf), (ti,)) - yi).reshape(1)

    blk = ResidualBlock(row, (torch.as_tensor(t), torch.as_tensor(y)))
    mu, losses = 1e-3, []
    for _ in range(40):
        out = lm_step(model, [blk], mu)
        mu = out["mu"]
        assert out["loss_after"] <= out["loss_before"]
        losses.append(out["loss_after"])
    ref = scipy.optimize.least_squares(lambda th: th[0] * np.exp(th[1] * t) - y, [0.5, -0.2],
                                       xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
    # the minimiser is determined to ~1e-10 (flat loss); the loss and gradient much tighter
    np.testing.assert_allclose(model.theta.detach().numpy(), ref.x, rtol=1e-8)
    assert losses[-1] == pytest.approx(2 * ref.cost, rel=1e-12)
    th = model.theta.detach().numpy()
    e = np.exp(th[1] * t)
    grad = np.array([np.sum((th[0] * e - y) * e), np.sum((th[0] * e - y) * th[0] * t * e)])
    assert np.abs(grad).max() < 1e-10  # round-off of sums of O(1) terms


def test_a_step_that_cannot_decrease_the_loss_leaves_the_parameters_unchanged():
    # at the exact minimiser no step decreases the loss: every trial is rejected
    A, b, model, row = _linear_problem(30, 3, seed=1)
    ref = np.linalg.lstsq(A, b, rcond=None)[0]
    with torch.no_grad():
        model.weight.copy_(torch.as_tensor(ref)[None])
    before = model.weight.detach().clone()
    out = lm_step(model, [ResidualBlock(row, (torch.as_tensor(A), torch.as_tensor(b)))],
                  mu=1e-3, max_tries=3)
    assert not out["accepted"] and out["tries"] == 3 and out["mu"] > 1e-3
    assert torch.equal(model.weight.detach(), before)
