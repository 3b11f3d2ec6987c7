"""Stage 1 (kkl_casadi.info): SPD network, inverse-PDRE residual, training, checkpoints."""

import json
import logging

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import torch
from torch import nn

import kkl_casadi
from kkl_casadi import systems
from kkl_casadi.storage import save_checkpoint
from kkl_casadi.errors import CheckpointError, ConfigError, DataError
from kkl_casadi.riccati import equilibrium_info, exact_info_inv
from kkl_casadi.riccati import (PRESETS, InfoInvNet, load_info_inv, pdre_residual, riccati_targets,
                             train_info_inv)

VDP_DOMAIN = ([-2.5, -3.5], [2.5, 3.5])


@pytest.mark.parametrize("nx", [1, 2, 3])
@pytest.mark.parametrize("scale", [1e-3, 1.0, 30.0])
def test_spd_by_construction(nx, scale):
    g = torch.Generator().manual_seed(nx)
    dom = ([-1.0] * nx, [2.0] * nx)
    net = InfoInvNet(nx, dom, hidden=(16, 16), eps=1e-3)
    with torch.no_grad():
        for p in net.parameters():  # extreme parameter values
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    x = 50 * torch.randn(500, nx, generator=g, dtype=torch.float64)  # also far outside
    P = net(x)
    assert P.shape == (500, nx, nx)
    assert torch.equal(P, P.transpose(-1, -2))
    lam = torch.linalg.eigvalsh(P)
    # λ_min ≥ ε exactly; eigvalsh itself is accurate to ~ machine eps · λ_max
    tol = 64 * torch.finfo(torch.float64).eps * lam[:, -1:]
    assert torch.all(lam >= 1e-3 - tol)
    assert torch.all(torch.isfinite(lam))


def test_anchor_is_exact_for_any_parameters():
    S = np.array([[2.0, 0.5], [0.5, 1.0]])
    net = InfoInvNet(2, VDP_DOMAIN, hidden=(8,), ref=S, anchor=[0.3, -0.2])
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p))
    P = net(torch.tensor([0.3, -0.2], dtype=torch.float64))
    assert np.abs(P.detach().numpy() - S).max() < 1e-13
    # a float32 round trip rounds the buffers; restore_buffers makes the anchor exact again
    net.float().double()
    rounded = net(torch.tensor([0.3, -0.2], dtype=torch.float64)).detach().numpy()
    assert np.abs(rounded - S).max() > 1e-10
    P = net.restore_buffers()(torch.tensor([0.3, -0.2], dtype=torch.float64))
    assert np.abs(P.detach().numpy() - S).max() < 1e-13


def test_lie_term_matches_finite_difference():
    vdp = systems.van_der_pol()
    st = vdp.to_torch()
    net = InfoInvNet(2, vdp.domain, hidden=(16, 16))
    net.reset_parameters(torch.Generator().manual_seed(0))
    x = torch.tensor([[0.3, -1.2], [2.0, 1.0], [-1.1, 0.4]], dtype=torch.float64)
    fx = st.f(x)
    _, lf = torch.func.jvp(net, (x,), (fx,))
    h = 1e-5
    fd = (net(x + h * fx) - net(x - h * fx)) / (2 * h)
    # central differences: O(h²) truncation + O(eps/h) round-off, measured 3e-11
    assert (lf - fd).abs().max().item() < 1e-9
    # the residual uses exactly this term: with Q, R fixed its L_f part is linear in the net
    Pi = net(x)
    A, C = st.A(x), st.C(x)
    manual = -lf + Pi @ A.mT + A @ Pi - Pi @ C.mT @ C @ Pi + torch.eye(2, dtype=x.dtype)
    rho = pdre_residual(net, st, x, np.eye(2), 1.0)
    assert (rho - manual).abs().max() <= 1e-13 * manual.abs().max()


@pytest.mark.parametrize("anchor", [None, [0.3, -0.2]])
def test_hand_written_tangent_equals_torch_func_jvp(anchor):
    S = np.array([[2.0, 0.5], [0.5, 1.0]])
    net = InfoInvNet(2, VDP_DOMAIN, hidden=(9, 7), ref=S, anchor=anchor)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype))
    x = 3 * torch.randn(40, 2, generator=g, dtype=torch.float64)
    v = torch.randn(40, 2, generator=g, dtype=torch.float64)
    P_ref, D_ref = torch.func.jvp(net, (x,), (v,))
    P, D = net.jvp(x, v)
    assert (P - P_ref).abs().max() <= 1e-13 * P_ref.abs().max()
    assert (D - D_ref).abs().max() <= 1e-13 * D_ref.abs().max()
    P1, D1 = net.jvp(x[3], v[3])  # unbatched
    assert (D1 - D_ref[3]).abs().max() <= 1e-13 * D_ref.abs().max()


class _ClosedForm(nn.Module):
    """Π(x) = [[1 + x1², x1 x2], [x1 x2, 2 + x2²]]."""

    def forward(self, x):
        x1, x2 = x[..., 0], x[..., 1]
        row0 = torch.stack([1 + x1 ** 2, x1 * x2], -1)
        row1 = torch.stack([x1 * x2, 2 + x2 ** 2], -1)
        return torch.stack([row0, row1], -2)


def test_residual_of_closed_form_network():
    vdp = systems.van_der_pol()
    st = vdp.to_torch()
    Q = np.array([[1.0, 0.2], [0.2, 0.5]])
    R = 0.3
    rng = np.random.default_rng(0)
    xs = rng.uniform([-2.5, -3.5], [2.5, 3.5], size=(20, 2))
    rho = pdre_residual(_ClosedForm(), st, torch.as_tensor(xs), Q, R).numpy()
    for x, r in zip(xs, rho):
        x1, x2 = x
        f = np.array([x2, (1 - x1 ** 2) * x2 - x1])
        dPi_dx1 = np.array([[2 * x1, x2], [x2, 0.0]])
        dPi_dx2 = np.array([[0.0, x1], [x1, 2 * x2]])
        LfPi = dPi_dx1 * f[0] + dPi_dx2 * f[1]
        Pi = np.array([[1 + x1 ** 2, x1 * x2], [x1 * x2, 2 + x2 ** 2]])
        A = np.array([[0.0, 1.0], [-2 * x1 * x2 - 1, 1 - x1 ** 2]])
        C = np.array([[1.0, 0.0]])
        exact = -LfPi + Pi @ A.T + A @ Pi - Pi @ C.T @ C @ Pi / R + Q
        assert np.abs(r - exact).max() < 1e-10 * max(1.0, np.abs(exact).max())


class _Const(nn.Module):
    def __init__(self, S):
        super().__init__()
        self.register_buffer("S", torch.as_tensor(S))

    def forward(self, x):
        return self.S.expand(*x.shape[:-1], *self.S.shape) + 0 * x.sum(-1)[..., None, None]


@pytest.mark.parametrize("nx", [2, 3])
def test_residual_vanishes_for_linear_system_at_S(nx):
    rng = np.random.default_rng(nx)
    A = rng.normal(size=(nx, nx))
    C = rng.normal(size=(1, nx))
    Q, R = np.eye(nx) * 0.7, np.array([[0.4]])
    S = scipy.linalg.solve_continuous_are(A.T, C.T, Q, R)
    lin = systems.linear(A, C)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(50, nx)))
    rho = pdre_residual(_Const(S), lin.to_torch(), x, Q, R)
    assert rho.abs().max().item() < 1e-10 * max(1.0, np.abs(S).max())


def test_residual_bad_inputs():
    vdp = systems.van_der_pol()
    net = InfoInvNet(2, vdp.domain, hidden=(4,))
    with pytest.raises(DataError):
        pdre_residual(net, vdp.to_torch(), torch.tensor([[np.nan, 0.0]], dtype=torch.float64),
                      np.eye(2), 1.0)
    with pytest.raises(DataError):
        net(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ConfigError):
        pdre_residual(net, vdp.to_torch(), torch.zeros(1, 2, dtype=torch.float64),
                      np.eye(3), 1.0)


def test_train_smoke_vdp_metrics_and_roundtrip(tmp_path):
    vdp = systems.van_der_pol()
    model, met = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, out=tmp_path,
                            progress=False)
    for key in ("pdre_residual_mse", "lambda_min_pinv", "equilibrium", "equilibrium_are_rel_err",
                "train_seconds", "pdre_residual_rel", "equilibrium_note"):
        assert key in met
    assert met["equilibrium"] == [0.0, 0.0]
    # P̂⁻¹(x_eq) against the filter ARE of the CasADi linearization, solved here by scipy
    x_eq = np.zeros(2)
    A0 = np.array(ca.Function("A0", [vdp.x], [ca.jacobian(vdp.f_expr, vdp.x)])(x_eq))
    C0 = np.array(ca.Function("C0", [vdp.x], [ca.jacobian(vdp.h_expr, vdp.x)])(x_eq))
    assert np.array_equal(A0, [[0.0, 1.0], [-1.0, 1.0]]) and np.array_equal(C0, [[1.0, 0.0]])
    S_ref = scipy.linalg.solve_continuous_are(A0.T, C0.T, np.eye(2), np.eye(1))
    with torch.no_grad():
        P_eq = model(torch.as_tensor(x_eq)).numpy()
    err = np.linalg.norm(P_eq - S_ref) / np.linalg.norm(S_ref)
    assert err < 1e-10, err
    assert abs(met["equilibrium_are_rel_err"] - err) <= 1e-12
    # SPD on the λ_min grid of the metrics (41 × 41 over the domain), recomputed here
    axes = [np.linspace(lo, hi, PRESETS["smoke"]["grid"]) for lo, hi in zip(*vdp.domain)]
    xg = torch.as_tensor(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2))
    with torch.no_grad():
        lam = torch.linalg.eigvalsh(model(xg))
    assert float(lam[:, 0].min()) > 0
    assert met["lambda_min_pinv"] == pytest.approx(float(lam[:, 0].min()), rel=1e-12)
    assert met["lambda_max_pinv"] == pytest.approx(float(lam[:, -1].max()), rel=1e-12)
    on_disk = json.loads((tmp_path / "stage1.json").read_text())
    assert on_disk["pdre_residual_mse"] == pytest.approx(met["pdre_residual_mse"], rel=1e-12)
    x = torch.as_tensor(np.random.default_rng(1).uniform(-2, 2, size=(30, 2)))
    for path in (tmp_path, tmp_path / "info_inv.pt"):
        loaded = load_info_inv(path)
        assert torch.equal(loaded(x), model(x))
    assert kkl_casadi.load_info_inv(tmp_path).meta["fingerprint"] == vdp.fingerprint
    # recomputed metrics from the loaded model agree
    from kkl_casadi.riccati import stage1_metrics
    again = stage1_metrics(load_info_inv(tmp_path), vdp, np.eye(2), 1.0,
                           grid=PRESETS["smoke"]["grid"], n_val=PRESETS["smoke"]["n_val"], seed=3)
    assert again["lambda_min_pinv"] == pytest.approx(met["lambda_min_pinv"], rel=1e-12)


def test_checkpoint_refusals(tmp_path):
    vdp = systems.van_der_pol()
    train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", out=tmp_path, progress=False)
    with pytest.raises(CheckpointError):  # other Q
        train_info_inv(vdp, 2 * np.eye(2), 1.0, preset="smoke", out=tmp_path, progress=False)
    with pytest.raises(CheckpointError):  # other R
        train_info_inv(vdp, np.eye(2), 0.01, preset="smoke", out=tmp_path, progress=False)
    with pytest.raises(CheckpointError):  # other system
        train_info_inv(systems.van_der_pol(mu=2.0), np.eye(2), 1.0, preset="smoke", out=tmp_path,
                   progress=False)
    with pytest.raises(CheckpointError):
        load_info_inv(tmp_path / "nothing_here")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError):
        load_info_inv(foreign)
    other = tmp_path / "other.pt"
    save_checkpoint(other, "kkl_observer", {"x": 1}, {"model": {}})
    with pytest.raises(CheckpointError):
        load_info_inv(other)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_info_inv(garbage)
    with pytest.raises(CheckpointError):
        load_info_inv(tmp_path, expect={"fingerprint": "someone-else"})


def test_resume_equals_uninterrupted(tmp_path):
    vdp = systems.van_der_pol()
    full, m_full = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, progress=False)
    part, m_part = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                              progress=False, stop_after=2)
    assert not m_part["completed"] and m_part["epochs_run"] == 2
    res, m_res = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                            progress=False)
    assert m_res["completed"] and m_res["epochs_run"] == PRESETS["smoke"]["epochs"]
    x = torch.as_tensor(np.random.default_rng(2).uniform(-2, 2, size=(20, 2)))
    assert torch.equal(res(x), full(x))
    assert m_res["pdre_residual_mse"] == m_full["pdre_residual_mse"]
    # reloading the finished run adds no training time (it used to add the setup each time)
    _, m_again = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                            progress=False)
    assert m_again["train_seconds"] == m_res["train_seconds"]
    # same seed -> same numbers; another seed -> other numbers
    again, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, progress=False)
    assert torch.equal(again(x), full(x))
    other, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=6, progress=False)
    assert not torch.equal(other(x), full(x))


def test_duffing_equilibrium_reported_not_fitted():
    duff = systems.reverse_duffing()
    _, met = train_info_inv(duff, np.eye(2), 1.0, preset="smoke", progress=False)
    assert met["equilibrium"] == [0.0, 0.0]
    assert met["equilibrium_are_rel_err"] is None
    assert "not detectable" in met["equilibrium_note"]
    rec = met["equilibria"][0]
    assert rec["S"] is None and "near_box_0.05" in rec and len(rec["pinv_eigs_at_eq"]) == 2
    # no P̂⁻¹ beats the ARE floor at the undetectable equilibrium (f = 0 there)
    assert abs(rec["are_residual_floor"] - 0.5) < 1e-10
    assert rec["residual_rel_at_eq"] >= rec["are_residual_floor"] - 1e-12


def test_three_state_linear_and_matrix_weights():
    A = np.array([[0.1, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, 0.2]])
    C = np.array([[1.0, 0.0, 0.0]])
    lin = systems.linear(A, C)
    Q = np.diag([1.0, 0.5, 0.2])
    model, met = train_info_inv(lin, Q, [[0.5]], preset="smoke", progress=False)
    S = scipy.linalg.solve_continuous_are(A.T, C.T, Q, np.array([[0.5]]))
    assert np.allclose(met["equilibria"][0]["S"], S, rtol=1e-10, atol=1e-12)
    with torch.no_grad():
        P0 = model(torch.zeros(4, 3, dtype=torch.float64))
    assert P0.shape == (4, 3, 3)
    err = np.linalg.norm(P0.numpy() - S, axis=(1, 2)).max() / np.linalg.norm(S)
    assert err < 1e-10, err


def test_bad_inputs():
    vdp = systems.van_der_pol()
    with pytest.raises(ConfigError):
        train_info_inv(vdp, np.eye(2), 0.0, preset="smoke", progress=False)      # R not PD
    with pytest.raises(ConfigError):
        train_info_inv(vdp, -np.eye(2), 1.0, preset="smoke", progress=False)     # Q not PSD
    with pytest.raises(ConfigError):
        train_info_inv(vdp, np.eye(3), 1.0, preset="smoke", progress=False)      # Q shape
    with pytest.raises(ConfigError):
        train_info_inv(vdp, np.eye(2), 1.0, preset="nope", progress=False)
    with pytest.raises(ConfigError):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", options={"epochs": 0},
                   progress=False)
    with pytest.raises(ConfigError):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", options={"lr_typo": 1},
                   progress=False)
    # a domain where f blows up: f = 1/x1 on a box containing x1 = 0
    x = ca.SX.sym("x", 2)
    blow = kkl_casadi.SymbolicSystem(x, ca.vertcat(1 / x[0], -x[1]), x[0],
                                     domain=([-1, -1], [1, 1]), name="blowup")
    with pytest.raises(DataError):
        train_info_inv(blow, np.eye(2), 1.0, preset="smoke", progress=False)
    with pytest.raises(DataError):
        InfoInvNet(2, ([0, 0], [0, 1]))  # empty box


# ---- supervision from Riccati integration along characteristics
A_FOCUS = np.array([[0.3, 1.0], [-1.0, 0.2]])      # unstable focus: characteristics leave 0
A_SLOW = np.array([[-0.1, 1.0], [-1.0, -0.1]])     # slowly stable: characteristics enter


def test_riccati_targets_linear_exact_from_equilibrium():
    Q, R = np.eye(2), np.array([[0.3]])
    C = np.array([[1.0, 0.0]])
    S = scipy.linalg.solve_continuous_are(A_FOCUS.T, C.T, Q, R)
    lin = systems.linear(A_FOCUS, C, domain=([-2, -2], [2, 2]))
    x = torch.tensor([[0.3, 0.1], [-0.5, 0.4], [1.0, -1.2]], dtype=torch.float64)
    out = riccati_targets(lin.to_torch(), x, Q, R, domain=lin.domain,
                          equilibria=[(np.zeros(2), S)], T=40.0, dt=0.08)
    assert out["from_eq"].all() and out["valid"].all()
    assert (out["x"] - x).abs().max() < 1e-5  # the forward pass ends next to the sample
    # S is a fixed point of the Riccati ODE: only round-off moves Π (measured 2e-15 relative)
    assert np.abs(out["Pi"].numpy() - S).max() < 1e-12 * np.abs(S).max()


def test_riccati_targets_inflow_forgets_start():
    Q, R = np.eye(2), np.array([[1.0]])
    C = np.array([[1.0, 0.0]])
    S = scipy.linalg.solve_continuous_are(A_SLOW.T, C.T, Q, R)
    lin = systems.linear(A_SLOW, C, domain=([-2, -2], [2, 2]))
    # deep inside: ≥ 20 s of history from the inflow boundary; at the boundary: none
    x = torch.tensor([[0.1, 0.0], [0.0, -0.15], [1.99, 0.0]], dtype=torch.float64)
    out = riccati_targets(lin.to_torch(), x, Q, R, domain=lin.domain, pi0=5 * np.eye(2),
                          T=25.0, dt=0.1, tol=1e-3)
    assert not out["from_eq"].any()
    assert out["valid"].tolist() == [True, True, False]
    err = np.abs(out["Pi"][:2].numpy() - S).max() / np.abs(S).max()
    assert err < 1e-4 and out["spread"][2] > 0.1


def test_riccati_targets_match_vdp_characteristics_oracle():
    vdp = systems.van_der_pol()
    Q, R = np.eye(2), 1.0
    eq = equilibrium_info(vdp, [0.0, 0.0], Q, R)
    x = torch.tensor([[0.3, 0.1], [-0.2, 0.4]], dtype=torch.float64)
    out = riccati_targets(vdp.to_torch(), x, Q, R * np.eye(1), domain=vdp.domain,
                          equilibria=[(eq.x, eq.S)], T=16.0, dt=0.04)
    assert out["valid"].all() and out["from_eq"].all()
    ex = exact_info_inv(vdp, out["x"].numpy(), Q, R)
    rel = np.linalg.norm(out["Pi"].numpy() - ex, axis=(1, 2)) / np.linalg.norm(ex, axis=(1, 2))
    assert rel.max() < 1e-6


def test_riccati_targets_bad_input():
    vdp = systems.van_der_pol()
    with pytest.raises(DataError):
        riccati_targets(vdp.to_torch(), torch.tensor([[np.inf, 0.0]], dtype=torch.float64),
                        np.eye(2), np.eye(1), domain=vdp.domain)
    with pytest.raises(ConfigError):
        riccati_targets(vdp.to_torch(), torch.zeros(1, 2, dtype=torch.float64), np.eye(2),
                        np.eye(1), domain=vdp.domain, T=-1.0)


def test_training_uses_riccati_targets_and_validates_options():
    vdp = systems.van_der_pol()
    _, met = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", progress=False,
                        options={"epochs": 1})
    tg = met["riccati_targets"]
    assert tg["n"] == PRESETS["smoke"]["sup_n"] and 0 <= tg["from_eq"] <= tg["valid"] <= tg["n"]
    assert tg["valid"] > 0
    _, off = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", progress=False,
                        options={"epochs": 1, "sup_weight": 0.0, "res_norm": 0.0})
    assert off["riccati_targets"]["n"] == 0
    for bad in ({"sup_weight": -1.0}, {"res_norm": -0.5}, {"grow": 2.0}, {"sup_T": 0.0}):
        with pytest.raises(ConfigError):
            train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", progress=False, options=bad)


def test_precomputed_terms_give_the_same_residual():
    vdp = systems.van_der_pol()
    st = vdp.to_torch()
    net = InfoInvNet(2, VDP_DOMAIN, hidden=(8,))
    x = torch.as_tensor(np.random.default_rng(4).uniform(-2, 2, size=(50, 2)))
    R = np.array([[0.3]])
    terms = kkl_casadi.riccati.pdre_terms(st, x, R)
    assert torch.equal(pdre_residual(net, st, x, np.eye(2), R, terms=terms),
                       pdre_residual(net, st, x, np.eye(2), R))
    with pytest.raises(DataError):
        kkl_casadi.riccati.pdre_terms(st, torch.full((2, 2), float("nan"), dtype=torch.float64), R)


_LM = {"polish_method": "lm", "polish_iters": 6, "polish_chunk": 2, "lm_rows": 200,
       "lm_sup_rows": 64}


@pytest.mark.parametrize("dtype,method", [("float64", "lbfgs"), ("float32", "lbfgs"),
                                          ("float64", "lm")])
def test_polish_lowers_the_plain_residual_and_resumes_exactly(tmp_path, dtype, method):
    # float32: Adam in float32, the polish in float64 (also across the resume)
    vdp = systems.van_der_pol()
    ov = dict(_LM) if method == "lm" else {}
    adam, m_adam = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, progress=False,
                              options=dict(ov, polish_iters=0), dtype=dtype)
    full, m_full = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, progress=False,
                              dtype=dtype, options=ov)
    n = ov.get("polish_iters", PRESETS["smoke"]["polish_iters"])
    assert m_adam["polish_evals"] == 0 and m_full["polish_evals"] == n
    # the polish on the plain mean square of eq:P_residual: a real decrease, not "no worse"
    assert m_full["pdre_residual_rel"] < (0.7 if method == "lbfgs" else 0.1) * \
        m_adam["pdre_residual_rel"]
    # stop inside the polish (4 Adam epochs + 1 chunk), then resume: bit-identical result
    _, m_part = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, out=tmp_path,
                           progress=False, stop_after=PRESETS["smoke"]["epochs"] + 1,
                           dtype=dtype, options=ov)
    assert not m_part["completed"] and 0 < m_part["polish_evals"] < n
    res, m_res = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, out=tmp_path,
                            progress=False, dtype=dtype, options=ov)
    assert m_res["completed"] and m_res["polish_evals"] == n
    x = torch.as_tensor(np.random.default_rng(2).uniform(-2, 2, size=(20, 2)))
    assert torch.equal(res(x), full(x))
    assert m_res["pdre_residual_mse"] == m_full["pdre_residual_mse"]
    for bad in ({"polish_iters": -1}, {"polish_n": 10 ** 7}, {"polish_chunk": 0},
                {"polish_sup": -1.0}, {"polish_iters": 2.5}, {"polish_method": "newton"},
                {"lm_rows": 0}, {"lm_mu": -1.0}):
        with pytest.raises(ConfigError):
            train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", progress=False, options=bad)


def test_loaded_network_equals_the_returned_one_after_a_float32_adam(tmp_path):
    # best weights from a float32 Adam phase (no polish): the loaded network must rebuild its
    # constant buffers in float64 exactly as train_info_inv's returned network does, else
    # stage 2 trained on the loaded one (a --jobs worker, evaluate, export) sees another P̂⁻¹
    cfg = dict(PRESETS["smoke"], name="smoke", dtype="float32", polish_iters=0)
    vdp = systems.van_der_pol()
    net, _ = train_info_inv(vdp, np.eye(2), 1.0, preset=cfg, seed=1, out=tmp_path, progress=False)
    loaded = load_info_inv(tmp_path)
    a, b = net.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_stage1_traj_fraction_samples_the_orbits_and_zero_keeps_uniform_draws():
    """traj_fraction: the first share of the training / validation samples and of the Riccati
    targets' starts lie on the oscillator's unit circle; 0 leaves the uniform draws bit for
    bit; bad values and systems with inputs are refused."""
    from helpers import oscillator
    from kkl_casadi.options import resolve_stage1_options as _resolve_preset
    from kkl_casadi.riccati.problem import Problem as _Problem
    from kkl_casadi.seeding import generator
    sysm = oscillator()
    Qn, Rn = np.eye(2), np.eye(1)
    p0 = _Problem(sysm, Qn, Rn, _resolve_preset("smoke", None), 4, None, "cpu")
    g = generator(4)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in sysm.domain)
    n_tr, n_va = PRESETS["smoke"]["n_train"], PRESETS["smoke"]["n_val"]
    assert torch.equal(p0.x_tr, lo + (hi - lo) * torch.rand(n_tr, 2, generator=g,
                                                            dtype=torch.float64))
    assert torch.equal(p0.x_va, lo + (hi - lo) * torch.rand(n_va, 2, generator=g,
                                                            dtype=torch.float64))
    cfg = _resolve_preset("smoke", {"traj_fraction": 0.25})
    p = _Problem(sysm, Qn, Rn, cfg, 4, None, "cpu")
    for xs, n in ((p.x_tr, n_tr), (p.x_va, n_va)):
        on = (xs.norm(dim=-1) - 1).abs() < 2e-3
        m = round(0.25 * n)
        assert on[:m].all() and on[m:].double().mean() < 0.1
    assert torch.equal(p.x_tr[round(0.25 * n_tr):], p0.x_tr[round(0.25 * n_tr):])
    tg = p._riccati_targets(*p._box)      # the flow keeps |x|: the targets stay on the circle
    on = (tg["x"].norm(dim=-1) - 1).abs() < 5e-3
    m = round(0.25 * cfg["sup_n"])
    assert on[:m].all() and on[m:].double().mean() < 0.1
    # traj_speed reaches the sampler: other states of the same orbits (the oscillator's speed
    # is constant, so arc length and time give the same law)
    ps = _Problem(sysm, Qn, Rn, _resolve_preset("smoke", {"traj_fraction": 0.25,
                                                          "traj_speed": 1.0}), 4, None, "cpu")
    m = round(0.25 * n_tr)
    assert ((ps.x_tr[:m].norm(dim=-1) - 1).abs() < 2e-3).all()
    assert not torch.equal(ps.x_tr[:m], p.x_tr[:m])
    for bad in ({"traj_fraction": 1.5}, {"traj_fraction": -0.1}, {"traj_horizon": 0.0},
                {"traj_speed": 1.5}, {"traj_speed": -0.5}):
        with pytest.raises(ConfigError, match="traj_"):
            _resolve_preset("smoke", bad)
    with pytest.raises(ConfigError, match="autonomous"):
        train_info_inv(systems.get_system("forced_vdp"), preset="smoke", progress=False,
                   options={"traj_fraction": 0.5})


def test_val_metric_relative_weights_each_validation_sample_as_the_adam_loss():
    """val_metric="relative": the validation loss is the mean over the validation samples of
    ‖ϱ‖²/ω² (res_norm = 1), ω = 1 + (2‖P̂⁻¹Aᵀ‖ + ‖P̂⁻¹CᵀR⁻¹CP̂⁻¹‖ + ‖L_f P̂⁻¹‖)/‖Q‖, with
    L_f P̂⁻¹ by central differences and A, C from CasADi, plus the ARE term at the equilibrium;
    "plain" the unweighted mean; other values are refused."""
    from kkl_casadi.options import resolve_stage1_options as _resolve_preset
    from kkl_casadi.riccati.problem import Problem as _Problem
    from kkl_casadi.riccati.problem import init_model as _init_model
    vdp = systems.van_der_pol()
    Qn, Rn = np.diag([1.0, 2.0]), np.array([[0.5]])
    out = {}
    for metric in ("plain", "relative"):
        cfg = _resolve_preset("smoke", {"val_metric": metric})
        prob = _Problem(vdp, Qn, Rn, cfg, 3, None, "cpu")
        prob.bind(torch.float64)
        model = _init_model(prob, cfg, 3).double()
        with torch.no_grad():
            eq = float(prob.eq_loss(model)) if prob.use_eq else 0.0
        out[metric] = (prob.val_loss(model), eq)
    x = prob.x_va.double().numpy()
    fA = ca.Function("A", [vdp.x], [ca.jacobian(vdp.f_expr, vdp.x)])
    fC = ca.Function("C", [vdp.x], [ca.jacobian(vdp.h_expr, vdp.x)])
    ff = ca.Function("f", [vdp.x], [vdp.f_expr])

    def net(v):
        return model(torch.as_tensor(v)[None]).detach().numpy()[0]
    Rinv, qn, h = np.linalg.inv(Rn), float(np.sum(Qn ** 2)), 1e-6
    plain, rel = [], []
    for xi in x:
        A, C = np.array(fA(xi)), np.array(fC(xi))
        f = np.array(ff(xi)).ravel()
        Pi = net(xi)
        Lf = (net(xi + h * f) - net(xi - h * f)) / (2 * h)
        PiAt, PiGPi = Pi @ A.T, Pi @ C.T @ Rinv @ C @ Pi
        rho = PiAt + PiAt.T - PiGPi + Qn - Lf
        w = 1 + (2 * np.linalg.norm(PiAt) + np.linalg.norm(PiGPi) + np.linalg.norm(Lf)) \
            / np.sqrt(qn)
        plain.append(np.sum(rho ** 2))
        rel.append(np.sum(rho ** 2) / w ** 2)
    for metric, ref in (("plain", plain), ("relative", rel)):
        val, eq = out[metric]
        expect = np.mean(ref) / qn + eq
        # central differences of the network: O(h²) + O(eps/h) on L_f, measured 7e-12 relative
        assert abs(val - expect) <= 1e-7 * expect, (metric, val, expect)
    assert out["relative"][0] < out["plain"][0]
    with pytest.raises(ConfigError, match="val_metric"):
        _resolve_preset("smoke", {"val_metric": "median"})


def test_weights_kept_from_a_first_epoch_are_a_warning(monkeypatch, caplog):
    """A validation loss that only rises after the first epoch stops Adam after ``patience``
    epochs, keeps epoch 0 and says so in a warning that names the epoch and val_metric."""
    from kkl_casadi.riccati import train as tr
    calls = []

    def rising(self, model):
        calls.append(1)
        return float(len(calls))
    monkeypatch.setattr(tr.Problem, "val_loss", rising)
    with caplog.at_level(logging.WARNING, logger="kkl_casadi.riccati.train"):
        _, m = train_info_inv(systems.van_der_pol(), preset="smoke", progress=False,
                          options={"epochs": 12, "patience": 5, "polish_iters": 0})
    assert (m["best_epoch"], m["epochs_run"]) == (0, 6)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("lowest at epoch 0" in w and "val_metric" in w for w in warned), warned


def test_stage1_checkpoint_from_before_an_added_option_resumes(tmp_path):
    """A stage-1 checkpoint written before traj_fraction existed resumes under its default
    and is refused, naming the option, under another value; a finished run's metrics are
    reused only for the same options."""
    from kkl_casadi.storage import load_checkpoint
    from kkl_casadi.riccati.compat import ADDED_OPTIONS as _ADDED_OPTIONS
    from kkl_casadi.riccati.checkpoint import CHECKPOINT_NAME, KIND
    vdp = systems.van_der_pol()
    train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2, out=tmp_path, progress=False,
               stop_after=2)
    path = tmp_path / CHECKPOINT_NAME
    meta, st = load_checkpoint(path, KIND)
    for k in _ADDED_OPTIONS:
        del meta["preset"][k]
    save_checkpoint(path, KIND, meta, st)
    with pytest.raises(kkl_casadi.errors.CheckpointError, match="traj_fraction"):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2, out=tmp_path,
                   progress=False, options={"traj_fraction": 0.5})
    _, m = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2, out=tmp_path,
                      progress=False)
    assert m["completed"] and m["epochs_run"] == PRESETS["smoke"]["epochs"]
    assert (m["traj_fraction"], m["traj_horizon"], m["traj_speed"]) == (0.0, 30.0, 0.0)
    with pytest.raises(kkl_casadi.errors.CheckpointError, match="traj_fraction"):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2, out=tmp_path,
                   progress=False, options={"traj_fraction": 0.5})


def test_lm_max_rows_shrinks_both_lm_subsets_in_proportion():
    """(lm_rows + lm_sup_rows)·nx(nx+1)/2 Gram rows above lm_max_rows: both counts scale by
    cap / rows (floored, at least 1); the paper cap leaves nx <= 3 alone."""
    from kkl_casadi.options.stage1 import lm_sizes
    from kkl_casadi.options.stage1 import resolve_stage1_options as _resolve_preset
    cfg = dict(PRESETS["paper"])
    assert cfg["lm_max_rows"] == 10_500
    for nx, want in ((2, (1500, 250)), (3, (1500, 250)), (4, (900, 150)), (5, (600, 100))):
        assert lm_sizes(cfg, nx) == want
        assert sum(want) * nx * (nx + 1) // 2 <= 10_500
    assert lm_sizes(dict(cfg, lm_max_rows=0), 6) == (1500, 250)
    assert lm_sizes(dict(cfg, lm_max_rows=1), 4) == (1, 1)
    for bad in (-1, 2.5, True):
        with pytest.raises(ConfigError, match="lm_max_rows"):
            _resolve_preset("paper", {"lm_max_rows": bad})


def test_lm_steps_under_a_cap_equal_lm_steps_on_the_smaller_subsets(tmp_path):
    """A capped LM step draws the same subsets as lm_rows / lm_sup_rows set to the capped
    counts (bit for bit), not the uncapped ones; a checkpoint from before the option resumes
    under a cap that leaves its sizes alone and is refused under one that does not."""
    from kkl_casadi.storage import load_checkpoint
    from kkl_casadi.riccati.checkpoint import CHECKPOINT_NAME, KIND
    vdp = systems.van_der_pol()
    x = torch.as_tensor(np.random.default_rng(4).uniform(-2, 2, size=(20, 2)))

    def run(**ov):
        net, m = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, progress=False,
                            options=dict(_LM, **ov))
        return net(x), m

    # vdp: 3 rows a sample, 200 + 64 samples = 792 rows; a cap of 396 halves both
    capped, m = run(lm_max_rows=396)
    small, _ = run(lm_rows=100, lm_sup_rows=32)
    full, m_full = run()
    assert m["lm_step_samples"] == [100, 32] and m_full["lm_step_samples"] == [200, 64]
    assert torch.equal(capped, small) and not torch.equal(capped, full)
    train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path, progress=False,
               options=_LM, stop_after=PRESETS["smoke"]["epochs"] + 1)
    path = tmp_path / CHECKPOINT_NAME
    meta, st = load_checkpoint(path, KIND)
    del meta["preset"]["lm_max_rows"]
    save_checkpoint(path, KIND, meta, st)
    with pytest.raises(kkl_casadi.errors.CheckpointError, match="lm_max_rows"):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                   progress=False, options=dict(_LM, lm_max_rows=396))
    net, m = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                        progress=False, options=dict(_LM, lm_max_rows=792))
    assert m["completed"] and torch.equal(net(x), full)



def test_matrix_free_lm_follows_the_cholesky_lm_and_resumes(tmp_path):
    """``lm_solver="cg"`` solved tightly takes the Cholesky solver's steps (the same rows,
    the same damping): the trained P̂⁻¹ agrees closely; the cap does not apply to it
    (``lm_step_samples``), its CG iterations are counted, and an interrupted CG polish
    resumes to the same weights.  Bad solver options are refused by name."""
    from kkl_casadi.options.stage1 import lm_sizes
    from kkl_casadi.options.stage1 import resolve_stage1_options as _resolve_preset
    vdp = systems.van_der_pol()
    x = torch.as_tensor(np.random.default_rng(4).uniform(-2, 2, size=(20, 2)))
    tight = dict(_LM, lm_solver="cg", lm_cg_iters=3000, lm_cg_rtol=1e-12)
    chol, m_chol = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5,
                                  progress=False, options=_LM)
    cg, m_cg = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, progress=False,
                              options=tight)
    assert m_chol["lm_cg_products"] == 0 and m_cg["lm_cg_products"] > 6
    assert m_cg["lm_solver"] == "cg"
    with torch.no_grad():
        a, b = chol(x), cg(x)
    assert float((a - b).abs().max()) <= 1e-5 * float(a.abs().max())
    # the cap applies to the Gram rows of the Cholesky solver only
    cfg = dict(PRESETS["paper"], lm_solver="cg")
    assert lm_sizes(cfg, 4) == (1500, 250) and lm_sizes(PRESETS["paper"], 4) == (900, 150)
    # an interrupted CG polish resumes exactly
    loose = dict(_LM, lm_solver="cg", lm_cg_iters=20)
    ref, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, progress=False,
                            options=loose)
    train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path, progress=False,
                   options=loose, stop_after=PRESETS["smoke"]["epochs"] + 1)
    res, m = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                            progress=False, options=loose)
    assert m["completed"] and torch.equal(res(x), ref(x))
    with pytest.raises(kkl_casadi.errors.CheckpointError, match="lm_cg_iters"):
        train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=5, out=tmp_path,
                       progress=False, options=dict(loose, lm_cg_iters=21))
    for key, bad in (("lm_solver", "lu"), ("lm_cg_iters", 0), ("lm_cg_iters", 2.5),
                     ("lm_cg_rtol", 0.0), ("lm_cg_rtol", 1.0), ("lm_cg_rtol", True)):
        with pytest.raises(ConfigError, match=key):
            _resolve_preset("paper", {key: bad})

def test_plant_stage1_options_sit_under_the_overrides():
    from helpers import oscillator
    base = oscillator()
    own = systems.SymbolicSystem(base.x, base.f_expr, base.h_expr, domain=base.domain,
                                 init_box=base.init_box, name="oscillator",
                                 stage1_options={"traj_fraction": 0.5, "epochs": 2})
    assert own.fingerprint == base.fingerprint
    _, m = train_info_inv(own, preset="smoke", progress=False)
    assert (m["traj_fraction"], m["epochs_run"]) == (0.5, 2)
    _, m = train_info_inv(own, preset="smoke", progress=False, options={"traj_fraction": 0.0})
    assert (m["traj_fraction"], m["epochs_run"]) == (0.0, 2)
    assert systems.get_system("rossler").stage1_options["traj_fraction"] > 0
