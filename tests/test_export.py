"""kkl_casadi.casadi_to_torch: the CasADi → torch translator, checked against CasADi itself."""

import math

import casadi as ca
import numpy as np
import pytest
import torch

from kkl_casadi import to_torch
from kkl_casadi.errors import DataError, ExportError, InputTypeError, KKLError
from kkl_casadi.casadi_to_torch.ops import OPS

torch.set_default_dtype(torch.float64)

a, b = ca.SX.sym("a"), ca.SX.sym("b")

# op name -> (expression emitting it, sampler of (a, b) points inside the op's domain)
_R = (-3.0, 3.0)
_U = (-0.99, 0.99)
_P = (0.05, 3.0)
DOMAINS = {
    "ASIN": (_U, _R), "ACOS": (_U, _R), "ATANH": (_U, _R), "ERFINV": (_U, _R),
    "ACOSH": ((1.01, 4.0), _R), "LOG": (_P, _R), "SQRT": (_P, _R), "POW": (_P, _R),
    "CONSTPOW": (_P, _R), "LOG1P": ((-0.9, 3.0), _R), "INV": (_P, _R), "DIV": (_R, _P),
    "FMOD": ((-9.0, 9.0), (0.3, 2.5)), "REMAINDER": ((-9.0, 9.0), (0.3, 2.5)),
}
# edge points per op (a, b) where the op is defined, including ties and signed zeros
EDGES = {
    "REMAINDER": [(5.0, 2.0), (7.0, 2.0), (-5.0, 2.0), (-7.0, 2.0), (3.0, 2.0), (1.0, 2.0),
                  (4.5, 3.0), (-4.5, 3.0), (0.0, 2.0), (5.0, -2.0), (1e17, 3.0), (1.0, math.inf)],
    "FMOD": [(5.0, 2.0), (-5.0, 2.0), (5.0, -2.0), (0.0, 1.0), (1e17, 3.0)],
    "SIGN": [(0.0, 0.0), (-0.0, 0.0), (2.0, 0.0), (-2.0, 0.0)],
    "FABS": [(0.0, 0.0), (-3.0, 0.0)],
    "FLOOR": [(2.0, 0.0), (-2.5, 0.0), (2.5, 0.0)], "CEIL": [(2.0, 0.0), (-2.5, 0.0)],
    "LT": [(1.0, 1.0), (1.0, 2.0)], "LE": [(1.0, 1.0), (2.0, 1.0)],
    "EQ": [(1.0, 1.0), (1.0, 2.0)], "NE": [(1.0, 1.0), (1.0, 2.0)],
    "AND": [(0.0, 1.0), (2.0, -1.0), (0.0, 0.0)], "OR": [(0.0, 1.0), (0.0, 0.0)],
    "NOT": [(0.0, 0.0), (3.0, 0.0)], "IF_ELSE_ZERO": [(0.0, 5.0), (1.0, 5.0), (-2.0, 5.0)],
    "FMIN": [(1.0, 1.0), (math.nan, 1.0)], "FMAX": [(1.0, 1.0), (2.0, math.nan)],
    "ATAN2": [(0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0)],
    "COPYSIGN": [(2.0, -0.0), (-2.0, 3.0), (2.0, 0.0)],
    "HYPOT": [(3.0, 4.0), (0.0, 0.0), (1e200, 1e200)],
    "EXPM1": [(1e-12, 0.0), (0.0, 0.0)], "LOG1P": [(1e-12, 0.0), (0.0, 0.0)],
    "ERFINV": [(0.0, 0.0), (0.999999, 0.0)],
    "EXP": [(700.0, 0.0), (-745.0, 0.0)], "TANH": [(40.0, 0.0), (-40.0, 0.0)],
}


def op_expr(name):
    code = getattr(ca, "OP_" + name)
    arity = OPS[code][1]
    if name == "CONSTPOW":
        return a ** 2.5
    if arity == 1:
        return ca.SX.unary(code, a)
    return ca.SX.binary(code, a, b)


def casadi_eval(fun, *xs):
    """Evaluate a CasADi function at many points (columns of each input)."""
    F = fun.map(xs[0].shape[0])
    out = F(*[ca.DM(x.T) for x in xs])
    return np.array(out if not isinstance(out, (list, tuple)) else out[0]).T


def rel_err(t, c):
    t, c = np.asarray(t), np.asarray(c)
    same_nan = np.isnan(t) == np.isnan(c)
    assert same_nan.all(), "NaN patterns differ"
    ok = ~np.isnan(c)
    if not ok.any():
        return 0.0
    d = np.abs(t[ok] - c[ok])
    d[t[ok] == c[ok]] = 0.0  # equal infinities
    return float(np.max(d / np.maximum(1.0, np.abs(c[ok]))))


SUPPORTED = sorted({OPS[k][0] for k in OPS} - {"LIFT"})


@pytest.mark.parametrize("name", SUPPORTED)
def test_op_matrix(name):
    """Each op: it really is in the algorithm; values agree with CasADi at 1e-12 relative."""
    fun = ca.Function("op_" + name.lower(), [a, b], [op_expr(name)])
    codes = {fun.instruction_id(k) for k in range(fun.n_instructions())}
    assert getattr(ca, "OP_" + name) in codes, f"{name} not emitted"
    mod = to_torch(fun)
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    da, db = DOMAINS.get(name, (_R, _R))
    pa = rng.uniform(*da, 200)
    pb = rng.uniform(*db, 200)
    edges = EDGES.get(name, [])
    if edges:
        pa = np.concatenate([pa, [e[0] for e in edges]])
        pb = np.concatenate([pb, [e[1] for e in edges]])
    ref = np.array([float(fun(u, v)) for u, v in zip(pa, pb)])
    got = mod(torch.tensor(pa)[:, None], torch.tensor(pb)[:, None])
    assert got.shape == (pa.size, 1)
    if name == "ERFINV":
        # CasADi's own erfinv is a ~1e-6 approximation; torch's is exact to rounding.
        from scipy.special import erfinv
        assert rel_err(got[:, 0].numpy(), ref) <= 1e-5
        ref = erfinv(pa)
    assert rel_err(got[:, 0].numpy(), ref) <= 1e-12
    if name in ("REMAINDER", "FMOD", "SIGN", "FLOOR", "CEIL", "FABS", "COPYSIGN"):
        # exact ops must be bit-exact (including signed zeros)
        np.testing.assert_array_equal(np.copysign(1, got[:, 0].numpy()), np.copysign(1, ref))
        np.testing.assert_array_equal(got[:, 0].numpy(), ref)


def test_every_op_of_the_table_is_tested():
    assert set(SUPPORTED) | {"LIFT"} == {v[0] for v in OPS.values()}
    # the paper's ops and the list are all present
    for n in ["ADD", "TWICE", "INV", "SQ", "NEG", "POW", "CONSTPOW", "EXP", "LOG", "SQRT",
              "ATAN2", "FMIN", "FMAX", "FABS", "SIGN", "FLOOR", "CEIL", "FMOD", "REMAINDER",
              "IF_ELSE_ZERO", "ERF", "ERFINV", "LOG1P", "EXPM1", "HYPOT", "ACOSH", "ATANH"]:
        assert getattr(ca, "OP_" + n) in OPS


@pytest.mark.parametrize("name", SUPPORTED)
def test_op_gradients(name):
    """First derivatives of each op agree with CasADi's jacobian."""
    e = op_expr(name)
    fun = ca.Function("g", [a, b], [e])
    jac = ca.Function("j", [a, b], [ca.jacobian(e, ca.vertcat(a, b))])
    mod = to_torch(fun)
    rng = np.random.default_rng(7)
    da, db = DOMAINS.get(name, (_R, _R))
    pa = torch.tensor(rng.uniform(*da, 50), requires_grad=True)
    pb = torch.tensor(rng.uniform(*db, 50), requires_grad=True)
    out = mod(pa[:, None], pb[:, None])
    if not out.requires_grad:  # comparisons/logic: piecewise constant, no autograd graph
        out = out + 0 * (pa + pb)[:, None]
    ga, gb = torch.autograd.grad(out.sum(), (pa, pb), allow_unused=True)
    ga = torch.zeros_like(pa) if ga is None else ga
    gb = torch.zeros_like(pb) if gb is None else gb
    ref = np.array([np.array(jac(u, v)).ravel() for u, v in zip(pa.tolist(), pb.tolist())])
    if name == "ERFINV":  # exact derivative √π/2·exp(erfinv(a)²) (CasADi's erfinv is ~1e-7)
        from scipy.special import erfinv
        ref[:, 0] = math.sqrt(math.pi) / 2 * np.exp(erfinv(pa.detach().numpy()) ** 2)
    assert rel_err(ga.numpy(), ref[:, 0]) <= 1e-11
    assert rel_err(gb.numpy(), ref[:, 1]) <= 1e-11


def test_constants_are_exact():
    tiny = [1e-300, 5e-324, 1.2345678901234567e-17, 0.1, 1 / 3, -2.5e-9, 1e300]
    x = ca.SX.sym("x")
    fun = ca.Function("c", [x], [ca.vertcat(*[x * c for c in tiny], ca.SX(math.pi))])
    mod = to_torch(fun)
    got = mod(torch.tensor([[1.0]]))[0].numpy()
    np.testing.assert_array_equal(got, np.array(fun(1.0)).ravel())
    assert "1e-300" in mod.source and "5e-324" in mod.source


def test_constant_and_infinite_outputs():
    x = ca.SX.sym("x", 2)
    fun = ca.Function("k", [x], [ca.vertcat(ca.SX(np.inf), ca.SX(-np.inf), 3.0, x[0])])
    out = to_torch(fun)(torch.zeros(4, 2))
    assert out.shape == (4, 4)
    assert torch.isinf(out[:, 0]).all() and (out[:, 1] < 0).all() and (out[:, 2] == 3).all()


def test_register_reuse_and_ssa():
    """CasADi reuses work registers; the translation must not mix them up."""
    x = ca.SX.sym("x", 3)
    e = x[0]
    outs = []
    for k in range(30):
        e = ca.sin(e) * x[k % 3] + ca.cos(x[(k + 1) % 3])
        outs.append(e)
    fun = ca.Function("chain", [x], [ca.vertcat(*outs)])
    mod = to_torch(fun)
    pts = np.random.default_rng(0).uniform(-2, 2, (40, 3))
    assert rel_err(mod(torch.tensor(pts)).numpy(), casadi_eval(fun, pts)) <= 1e-12
    assert "x0[" in mod.source and "+=" not in mod.source  # straight-line SSA, no in-place


# --------------------------------------------------------------------------- systems
def _systems():
    from kkl_casadi import systems
    return [systems.van_der_pol(), systems.reverse_duffing(), systems.lorenz(),
            systems.rossler(), systems.van_der_pol(mu=2.5)]


@pytest.mark.parametrize("sys_idx", range(5))
def test_jacobian_and_hessian_vs_casadi(sys_idx):
    from torch.func import hessian, jacrev, vmap
    system = _systems()[sys_idx]
    ts = system.to_torch()
    rng = np.random.default_rng(sys_idx)
    lo, hi = system.domain
    pts = rng.uniform(lo, hi, (25, system.nx))
    X = torch.tensor(pts)
    J = vmap(jacrev(ts.f))(X)
    assert rel_err(J.numpy(), np.stack([np.array(system.A(p)) for p in pts])) <= 1e-10
    assert rel_err(ts.A(X).numpy(), J.numpy()) <= 1e-12
    # Hessian of each component of f vs CasADi
    for i in range(system.nx):
        Hc = ca.Function("H", [system.x], [ca.hessian(system.f_expr[i], system.x)[0]])
        Ht = vmap(hessian(lambda v: ts.f(v)[i]))(X)
        assert rel_err(Ht.numpy(), np.stack([np.array(Hc(p)) for p in pts])) <= 1e-10
    Cj = vmap(jacrev(ts.h))(X)
    assert rel_err(Cj.numpy(), ts.C(X).numpy()) <= 1e-12


@pytest.mark.parametrize("sys_idx", range(4))
def test_lie_derivatives_vs_torch_jvp(sys_idx):
    """Exported L_f^k h (k ≤ 3) equals repeated torch Jacobian-vector products along f."""
    from torch.func import jvp, vmap
    system = _systems()[sys_idx]
    ts = system.to_torch()
    X = torch.tensor(np.random.default_rng(3).uniform(*system.domain, (20, system.nx)))

    def lie(g):
        return lambda x: jvp(g, (x,), (ts.f(x),))[1]

    g = ts.h
    for k in range(4):
        ref = vmap(g)(X)
        got = to_torch(system.lie_derivative(order=k))(X)
        assert rel_err(got.numpy(), ref.numpy()) <= 1e-10, k
        g = lie(g)
    # the observability map stacks them
    O = to_torch(system.observability_map(2))(X)
    L = [to_torch(system.lie_derivative(order=k))(X) for k in range(3)]
    assert torch.equal(O, torch.cat(L, -1))


def test_lie_derivative_of_matrix_field():
    """L_f M for a matrix field M(x) vs a forward-mode directional derivative in torch."""
    from torch.func import jvp
    from kkl_casadi import systems
    system = systems.van_der_pol()
    x = system.x
    M = ca.vertcat(ca.horzcat(ca.exp(x[0]), x[0] * x[1]), ca.horzcat(ca.sin(x[1]), x[0] ** 3))
    Mf = to_torch(ca.Function("M", [x], [M]))
    LfM = to_torch(system.lie_derivative_matrix(M))
    f = system.to_torch().f
    X = torch.tensor(np.random.default_rng(1).uniform(-2, 2, (30, 2)))
    ref = jvp(Mf, (X,), (f(X),))[1]
    assert LfM(X).shape == (30, 2, 2)
    assert rel_err(LfM(X).numpy(), ref.numpy()) <= 1e-12


# --------------------------------------------------------------------------- fuzz
# ERFINV is left out: CasADi's own erfinv is a 1e-6 approximation (checked against scipy above)
UNARY = [n for n in SUPPORTED if OPS[getattr(ca, "OP_" + n)][1] == 1 and n != "ERFINV"]
BINARY = [n for n in SUPPORTED if OPS[getattr(ca, "OP_" + n)][1] == 2 and n != "PRINTME"]


def _safe(name, u, v):
    """Apply op ``name`` to operands mapped into its domain (keeps values finite)."""
    t = ca.tanh
    code = getattr(ca, "OP_" + name)
    if name in ("ASIN", "ACOS", "ATANH", "ERFINV"):
        return ca.SX.unary(code, 0.9 * t(u))
    if name == "ACOSH":
        return ca.SX.unary(code, 1.1 + u * u)
    if name in ("LOG", "SQRT", "INV"):
        return ca.SX.unary(code, 0.5 + u * u)
    if name == "LOG1P":
        return ca.SX.unary(code, u * u)
    if name in ("EXP", "EXPM1", "SINH", "COSH", "TAN"):
        return ca.SX.unary(code, t(u))
    if name == "CONSTPOW":
        return (0.5 + u * u) ** 1.5
    if name == "POW":
        return ca.SX.binary(code, 0.5 + u * u, t(v))
    if name == "DIV":
        return ca.SX.binary(code, u, 1.0 + v * v)
    if name in ("FMOD", "REMAINDER"):
        return ca.SX.binary(code, u, 0.7 + v * v)
    if name in UNARY:
        return ca.SX.unary(code, u)
    return ca.SX.binary(code, u, v)


def _random_dag(rng, n_in=3, n_nodes=12):
    xs = ca.SX.sym("x", n_in)
    pool = [xs[i] for i in range(n_in)] + [ca.SX(float(rng.uniform(-2, 2)))]
    ops = UNARY + BINARY
    for _ in range(n_nodes):
        name = ops[rng.integers(len(ops))]
        u = pool[rng.integers(len(pool))]
        v = pool[rng.integers(len(pool))]
        e = _safe(name, u, v)
        if rng.random() < 0.3:
            e = ca.tanh(e)  # keep magnitudes moderate for deep chains
        pool.append(e)
    outs = ca.vertcat(*pool[-3:])
    return xs, outs


def test_fuzz_random_dags():
    """300 seeded random DAGs over all ops: values (1e-10) and gradients (1e-9) vs CasADi."""
    rng = np.random.default_rng(2024)
    worst_v = worst_g = 0.0
    for trial in range(300):
        xs, outs = _random_dag(rng)
        fun = ca.Function(f"dag{trial}", [xs], [outs])
        jac = ca.Function("jfun", [xs], [ca.jacobian(outs, xs)])
        mod = to_torch(fun)
        pts = rng.uniform(-2, 2, (8, 3))
        X = torch.tensor(pts, requires_grad=True)
        Y = mod(X)
        ref = casadi_eval(fun, pts)
        worst_v = max(worst_v, rel_err(Y.detach().numpy(), ref))
        w = torch.tensor(rng.standard_normal(3))
        (g,) = torch.autograd.grad((Y * w).sum() + 0 * X.sum(), X)
        Jref = np.stack([np.array(jac(p)) for p in pts])           # (8, 3, 3)
        gref = np.einsum("i,nij->nj", w.numpy(), Jref)
        worst_g = max(worst_g, rel_err(g.numpy(), gref))
    assert worst_v <= 1e-10
    assert worst_g <= 1e-9


# --------------------------------------------------------------------------- shapes
def test_sparse_input_and_output_use_the_sparsity_pattern():
    """Nonzero k of a sparse matrix lives at (row[k], col[k]) — not at dense index k."""
    M = ca.SX.sym("M", ca.Sparsity.lower(3))
    v = ca.SX.sym("v", 3)
    out = ca.mtimes(M, v)                        # dense 3-vector
    S = ca.SX(ca.Sparsity.upper(3))
    S[0, 2] = M[2, 0] * v[0]
    S[1, 1] = M[1, 1] + 1
    S[0, 0] = M[2, 1]
    fun = ca.Function("sp", [M, v], [out, S])
    assert not fun.sparsity_out(1).is_dense()
    mod = to_torch(fun)
    rng = np.random.default_rng(5)
    Md = np.tril(rng.standard_normal((3, 3)))
    garbage = Md + np.triu(np.full((3, 3), 1e6), 1)   # structural zeros must be ignored
    vv = rng.standard_normal(3)
    o1, o2 = mod(torch.tensor(garbage)[None], torch.tensor(vv)[None])
    r1, r2 = fun(ca.DM(Md), ca.DM(vv))
    np.testing.assert_allclose(o1[0].numpy(), np.array(r1).ravel(), rtol=1e-14)
    assert o2.shape == (1, 3, 3)
    np.testing.assert_array_equal(o2[0].numpy(), np.array(ca.densify(r2)))
    assert o2[0, 1, 0] == 0 and o2[0, 2, 0] == 0  # structural zeros written as zeros


def test_matrix_io_and_multiple_outputs():
    X = ca.SX.sym("X", 2, 3)
    y = ca.SX.sym("y", 3)
    fun = ca.Function("mm", [X, y], [ca.mtimes(X, y), X.T @ X, ca.sum1(ca.sum2(X))])
    mod = to_torch(fun)
    rng = np.random.default_rng(0)
    Xv, yv = rng.standard_normal((2, 3)), rng.standard_normal(3)
    o = mod(torch.tensor(Xv)[None], torch.tensor(yv)[None])
    r = fun(ca.DM(Xv), ca.DM(yv))
    assert [t.shape for t in o] == [(1, 2), (1, 3, 3), (1, 1)]
    for t, c in zip(o, r):
        np.testing.assert_allclose(t[0].numpy().reshape(np.array(c).shape), np.array(c),
                                   rtol=1e-13, atol=1e-15)
    assert mod.input_shapes == [(2, 3), (3,)] and mod.output_shapes == [(2,), (3, 3), (1,)]


def test_batch_broadcasting():
    x = ca.SX.sym("x", 2)
    p = ca.SX.sym("p", 1)
    fun = ca.Function("bc", [x, p], [ca.vertcat(x[0] * p, p * 2, 1.0)])
    mod = to_torch(fun)
    X = torch.randn(5, 1, 2)
    P = torch.randn(3, 1)
    out = mod(X, P)
    assert out.shape == (5, 3, 3)
    torch.testing.assert_close(out[..., 0], X[..., 0] * P[..., 0], rtol=0, atol=0)
    torch.testing.assert_close(out[..., 1], (2 * P[..., 0]).expand(5, 3), rtol=0, atol=0)
    assert (out[..., 2] == 1).all()
    # unbatched input gives an unbatched output
    assert mod(torch.randn(2), torch.randn(1)).shape == (3,)


def test_float32_and_dtype_follow_inputs():
    from kkl_casadi import systems
    ts = systems.van_der_pol().to_torch()
    X = torch.randn(100, 2)
    f64 = ts.f(X)
    f32 = ts.f(X.float())
    assert f32.dtype == torch.float32 and ts.A(X.float()).dtype == torch.float32
    torch.testing.assert_close(f32.double(), f64, rtol=1e-5, atol=1e-5)
    with pytest.raises(DataError, match="dtype"):
        to_torch(ca.Function("two", [a, b], [a + b]))(torch.ones(1), torch.ones(1).float())


def test_mx_functions_via_expand():
    X = ca.MX.sym("X", 2)
    Wm = ca.DM([[1.0, 2.0], [3.0, 4.0]])
    fun = ca.Function("mx", [X], [ca.sin(ca.mtimes(Wm, X)) + ca.dot(X, X)])
    mod = to_torch(fun)
    pts = np.random.default_rng(2).standard_normal((10, 2))
    assert rel_err(mod(torch.tensor(pts)).numpy(), casadi_eval(fun, pts)) <= 1e-13


def test_vmap_jacfwd_and_double_backward():
    from torch.func import jacfwd, jacrev, vmap
    x = ca.SX.sym("x", 2)
    e = ca.vertcat(ca.remainder(3 * x[0], 1.3) * x[1], ca.if_else(x[0] > 0, x[1] ** 2, -x[1]))
    fun = ca.Function("nd", [x], [e])
    jac = ca.Function("J", [x], [ca.jacobian(e, x)])
    mod = to_torch(fun)
    X = torch.tensor([[0.7, 1.1], [-0.4, 2.0], [1.9, -0.3]])
    Jf = vmap(jacfwd(mod))(X)
    Jr = vmap(jacrev(mod))(X)
    ref = np.stack([np.array(jac(p)) for p in X.numpy()])
    assert rel_err(Jf.numpy(), ref) <= 1e-13 and rel_err(Jr.numpy(), ref) <= 1e-13


# --------------------------------------------------------------------------- refusals
def test_refuses_free_symbols():
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    fun = ca.Function("free", [x], [x * y], {"allow_free": True})
    with pytest.raises(ExportError, match=r"'free'.*free symbols.*y"):
        to_torch(fun)


def test_refuses_calls_naming_function_and_op():
    x = ca.SX.sym("x")
    g = ca.Function("g", [x], [ca.sin(x)], {"never_inline": True})
    fun = ca.Function("caller", [x], [g(x) * 2])
    with pytest.raises(ExportError, match=r"'caller'.*OP_CALL"):
        to_torch(fun)
    # an MX function whose expansion keeps a call (an integrator) is refused the same way
    X = ca.MX.sym("X", 2)
    intg = ca.integrator("I", "cvodes", {"x": X, "ode": -X}, 0, 1)
    with pytest.raises(ExportError, match="OP_CALL"):
        to_torch(ca.Function("withint", [X], [intg(x0=X)["xf"]]))


def test_refuses_non_functions_and_bad_calls():
    with pytest.raises(ExportError, match="casadi.Function"):
        to_torch(lambda x: x)
    mod = to_torch(ca.Function("two", [a, b], [a * b]))
    with pytest.raises(DataError, match="takes 2 input"):
        mod(torch.ones(1))
    with pytest.raises(DataError, match=r"trailing shape \(1,\).*reshape it to \(\.\.\., 1\)"):
        mod(torch.ones(3, 2), torch.ones(3, 1))
    with pytest.raises(InputTypeError, match=r"floating.*\.double\(\)"):
        mod(torch.ones(1, dtype=torch.int64), torch.ones(1, dtype=torch.int64))
    with pytest.raises(InputTypeError, match="torch.Tensor"):
        mod(np.ones(1), torch.ones(1))


def test_every_refusal_is_a_one_line_kkl_error():
    """Translation refusals and bad calls are KKLErrors (what the CLI reports as one line);
    wrong input types stay catchable as TypeError, wrong shapes as ValueError."""
    mod = to_torch(ca.Function("two", [a, b], [a * b]))
    x = ca.SX.sym("x")
    calls = [
        (lambda: to_torch("not a function"), ExportError),
        (lambda: to_torch(ca.Function("free", [x], [x * a], {"allow_free": True})), ExportError),
        (lambda: mod(torch.ones(1)), ValueError),
        (lambda: mod(torch.ones(2, 3), torch.ones(2, 1)), ValueError),
        (lambda: mod(torch.ones(1), torch.ones(1).float()), ValueError),
        (lambda: mod([1.0], torch.ones(1)), TypeError),
        (lambda: mod(torch.ones(1, dtype=torch.int32), torch.ones(1)), TypeError),
    ]
    for call, builtin in calls:
        with pytest.raises(KKLError) as info:
            call()
        assert isinstance(info.value, builtin)
        assert "\n" not in str(info.value) and ": " in str(info.value)


def test_source_is_readable_and_compiled_once():
    from kkl_casadi import systems
    mod = systems.van_der_pol().to_torch().f
    assert mod.source.startswith("def f(x0, _k):")
    assert "torch.stack" in mod.source
    assert systems.van_der_pol().to_torch().f is not mod  # new system, new export
    assert "n_instructions" in repr(mod)
