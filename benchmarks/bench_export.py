"""Benchmark of the CasADi → torch exporter (issue 2).

Batched evaluation at N = 50 000 points, float64, CPU, of
  * Van der Pol ``f`` and ``A = ∂f/∂x``,
  * a ≥ 1 000-instruction function (a scalar "network" of 150 tanh units in 3 inputs),
three ways, on the same work:
  * ``exported``: ``kkl_casadi.to_torch`` of the CasADi function,
  * ``hand``: the same scalar program written by hand in torch,
  * ``casadi``: CasADi ``map(N)`` built once, called on a DM input.
Forward, and forward + backward (vector-Jacobian product with a fixed seed; for CasADi the
value and the gradient come from one symbolic function mapped over N).
Median of 100 timed runs (interleaved, shuffled order) after 20 warm-up runs, one untimed pass
over all cases first (first calls of torch code pay for fresh allocations). Prints ratios.

Run:  python benchmarks/bench_export.py  [--n 50000] [--repeat 100]
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
import torch

from kkl_casadi import systems, to_torch

from common import arguments


def median_times(fns: dict, repeat, warmup=20):
    """Median wall time of each callable; every repetition runs all of them in a shuffled
    order, so slow drifts of the machine and cache effects affect all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    ts = {k: [] for k in fns}
    order = list(fns)
    rng = np.random.default_rng(0)
    for _ in range(repeat):
        rng.shuffle(order)  # no callable always runs right after another one's cache churn
        for k in order:
            fn = fns[k]
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in ts.items()}


def vdp_hand_f(x):
    x1, x2 = x[..., 0], x[..., 1]
    return torch.stack([x2, (1 - x1 * x1) * x2 - x1], dim=-1)


def vdp_hand_A(x):
    x1, x2 = x[..., 0], x[..., 1]
    z, o = torch.zeros_like(x1), torch.ones_like(x1)
    return torch.stack([z, o, -2 * x1 * x2 - 1, 1 - x1 * x1], dim=-1).unflatten(-1, (2, 2))


def make_big(K=150, seed=0):
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((K, 3))
    b = rng.standard_normal(K)
    v = rng.standard_normal((K, 2))
    x = ca.SX.sym("x", 3)
    out = [0, 0]
    for k in range(K):
        t = ca.tanh(W[k, 0] * x[0] + W[k, 1] * x[1] + W[k, 2] * x[2] + b[k])
        out[0] = out[0] + v[k, 0] * t
        out[1] = out[1] + v[k, 1] * t * t
    fun = ca.Function("big", [x], [ca.vertcat(*out)])

    def hand(X):
        x0, x1, x2 = X[..., 0], X[..., 1], X[..., 2]
        o0 = o1 = 0.0
        for k in range(K):
            t = torch.tanh(W[k, 0] * x0 + W[k, 1] * x1 + W[k, 2] * x2 + b[k])
            o0 = o0 + v[k, 0] * t
            o1 = o1 + v[k, 1] * t * t
        return torch.stack([o0, o1], dim=-1)
    return fun, hand


def casadi_value_and_grad(fun, seed_shape):
    """CasADi function x -> (fun(x), ∇_x <w, fun(x)>) for a fixed seed w of the output."""
    x = ca.SX.sym("x", fun.size1_in(0))
    y = fun(x)
    w = ca.DM(np.linspace(0.5, 1.5, int(np.prod(seed_shape))).reshape(seed_shape, order="F"))
    g = ca.gradient(ca.sum1(ca.sum2(y * w)), x)
    return ca.Function("vg", [x], [y, g])


def bench_case(name, fun, hand, n, nx, repeat, rng):
    X = torch.tensor(rng.uniform(-2, 2, (n, nx)))
    mod = to_torch(fun)
    out_shape = fun.size_out(0)
    seed = torch.tensor(np.linspace(0.5, 1.5, int(np.prod(out_shape))).reshape(
        out_shape, order="F"))
    seed = seed[:, 0] if out_shape[1] == 1 else seed
    # correctness first
    np.testing.assert_allclose(mod(X).numpy(), hand(X).numpy(), rtol=1e-12, atol=1e-12)
    F = fun.map(n)
    XD = ca.DM(X.numpy().T)
    VG = casadi_value_and_grad(fun, out_shape).map(n)

    def fb(f):
        def run():
            Xg = X.clone().requires_grad_(True)
            y = f(Xg)
            (g,) = torch.autograd.grad(y, Xg, seed.expand_as(y))
            return g
        return run

    g_exp = fb(mod)()
    g_ref = np.array(VG(XD)[1]).T
    np.testing.assert_allclose(g_exp.numpy(), g_ref, rtol=1e-10, atol=1e-10)
    res = {
        "fwd": median_times({"exported": lambda: mod(X), "hand": lambda: hand(X),
                             "casadi": lambda: F(XD)}, repeat),
        "fwd+bwd": median_times({"exported": fb(mod), "hand": fb(hand),
                                 "casadi": lambda: VG(XD)}, repeat),
    }
    print(f"\n{name}  (N = {n}, {fun.n_instructions()} CasADi instructions, float64, CPU, "
          f"{torch.get_num_threads()} torch threads)")
    print(f"  {'':9s} {'exported':>11s} {'hand torch':>11s} {'casadi map':>11s} "
          f"{'exp/hand':>9s} {'exp/casadi':>10s}")
    for mode, r in res.items():
        print(f"  {mode:9s} {r['exported'] * 1e3:9.3f}ms {r['hand'] * 1e3:9.3f}ms "
              f"{r['casadi'] * 1e3:9.3f}ms {r['exported'] / r['hand']:9.2f} "
              f"{r['exported'] / r['casadi']:10.3f}")
    return res


def _silent(fn):
    import contextlib
    import io

    def run(*a, **k):
        with contextlib.redirect_stdout(io.StringIO()):
            return fn(*a, **k)
    return run


def main():
    ap = arguments(__doc__)
    ap.add_argument("--n", type=int, default=50_000)
    ap.add_argument("--repeat", type=int, default=100)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    vdp = systems.van_der_pol()
    big, big_hand = make_big()
    assert big.n_instructions() >= 1000
    cases = [("Van der Pol f", vdp.f, vdp_hand_f, 2),
             ("Van der Pol A = df/dx", vdp.A, vdp_hand_A, 2),
             ("150-unit tanh network", big, big_hand, 3)]
    for name, fun, hand, nx in cases:  # untimed pass: warms the allocator for every case
        _silent(bench_case)(name, fun, hand, args.n, nx, 3, rng)
    for name, fun, hand, nx in cases:
        bench_case(name, fun, hand, args.n, nx, args.repeat, rng)
    print("\ntargets: exported/hand <= 1.3, exported/casadi < 1")


if __name__ == "__main__":
    main()
