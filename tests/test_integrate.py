"""The one RK4 (kkl_casadi.integrate): tensors and tuples of tensors, against the closed form
of RK4 on a linear ODE."""

import math

import torch

from kkl_casadi.integrate import rk4_step, rollout


def _rk4_factor(z):
    # RK4 applied to x' = λ x multiplies x by the degree-4 Taylor polynomial of e^z, z = λ h
    return 1 + z + z ** 2 / 2 + z ** 3 / 6 + z ** 4 / 24


def test_tensor_and_tuple_steps_match_the_closed_form():
    h, a, b = 0.3, -0.7, 1.3
    x = torch.tensor([[2.0]], dtype=torch.float64)
    S = torch.tensor([[[0.5]]], dtype=torch.float64)
    u = torch.tensor([[b]], dtype=torch.float64)
    # x' = a x + u (u held): exact RK4 value (x + b/a) r - b/a with r the RK4 factor
    one = rk4_step(lambda x_, u_: a * x_ + u_, x, u, h)
    r = _rk4_factor(a * h)
    assert math.isclose(float(one), (2.0 + b / a) * r - b / a, rel_tol=1e-14)
    # the tuple form integrates (x, S) jointly: S' = 2 a S (a covariance of x' = a x)
    x1, S1 = rk4_step(lambda s, u_: (a * s[0] + u_, 2 * a * s[1]), (x, S), u, h)
    assert float(x1) == float(one)
    assert math.isclose(float(S1), 0.5 * _rk4_factor(2 * a * h), rel_tol=1e-14)


def test_rollout_uses_u_k_on_step_k():
    u = torch.tensor([[[1.0], [0.0], [2.0]]], dtype=torch.float64)
    xs = rollout(lambda x_, u_: u_.expand_as(x_), torch.zeros(1, 1, dtype=torch.float64), u,
                 0.5)
    assert xs.shape == (1, 4, 1)
    assert torch.equal(xs[0, :, 0], torch.tensor([0.0, 0.5, 0.5, 1.5], dtype=torch.float64))
