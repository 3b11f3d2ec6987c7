"""Stage-1 kernels side by side: the LM Gram matrix J Jᵀ and the Adam step, old path vs new.

A historical study (see ``README.md`` here), kept runnable: the dense path it compares
against is the one stage 1 used before ``riccati.gram`` and ``InfoInvNet.jvp``.

Run (one heavy job at a time on shared machines)::

    flock /tmp/kkl_cpu.lock python benchmarks/experiments/bench_lm_gram.py

On the paper preset's sizes (VdP, InfoInvNet 3×64 tanh with the ARE anchor, 1000 residual
samples + 500 Riccati targets = 4500 rows against 8707 weights), it prints

* the time of one linearization (rows ``r`` and ``K = J Jᵀ``, float32 Gram as in the preset)
  with the dense per-row Jacobian (``least_squares.DenseRows``, ``vmap(jacrev)`` over all
  weights) and with the layer factors (``info_gram.FactoredRows``), their ratio and the
  largest relative difference of the two ``K``;
* the time of one Cholesky factorisation of ``K + λI`` (the other cost of an LM trial);
* the time of one Adam iteration on the residual (batch 1000, float32) with
  ``torch.func.jvp`` through the module and with ``InfoInvNet.jvp`` (hand-written tangent).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch
from torch.func import functional_call

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # benchmarks/common.py

from kkl_casadi import systems  # noqa: E402
from kkl_casadi.least_squares import DenseRows, ResidualBlock  # noqa: E402
from kkl_casadi.riccati import InfoInvNet, pdre_rho, pdre_terms  # noqa: E402
from kkl_casadi.riccati.gram import FactoredBlock, FactoredRows  # noqa: E402

from common import arguments, best_time  # noqa: E402

S_VDP = [[2.8612, 3.5933], [3.5933, 9.5490]]  # ARE solution at 0 (R = 1), 4 digits


def _best(fn, repeat):
    """Shortest of ``repeat`` timed calls after one warm-up (vmap/jacrev tracing)."""
    return best_time(fn, repeat, warmup=1)


def main(argv=None):
    ap = arguments(__doc__)
    ap.add_argument("--rows", type=int, default=1000, help="residual samples (3 rows each)")
    ap.add_argument("--sup-rows", type=int, default=500, help="Riccati targets (3 rows each)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    vdp = systems.van_der_pol()
    st = vdp.to_torch()
    net = InfoInvNet(2, vdp.domain, hidden=(64, 64, 64), ref=S_VDP, anchor=[0.0, 0.0])
    g = torch.Generator().manual_seed(0)
    lo, hi = (torch.as_tensor(b, dtype=torch.float64) for b in vdp.domain)
    x = lo + (hi - lo) * torch.rand(args.rows, 2, generator=g, dtype=torch.float64)
    xs = lo + (hi - lo) * torch.rand(args.sup_rows, 2, generator=g, dtype=torch.float64)
    with torch.no_grad():
        Pi = net(xs) + 0.3 * torch.eye(2, dtype=torch.float64)
    norm = Pi.square().sum((-1, -2)).sqrt()
    Q, R = torch.eye(2, dtype=torch.float64), torch.eye(1, dtype=torch.float64)
    fx, Ax, G = pdre_terms(st, x, R)
    iu = torch.triu_indices(2, 2)
    w = torch.tensor([1.0, math.sqrt(2.0), 1.0], dtype=torch.float64)
    s_res, s_sup = 1.0 / math.sqrt(2 * args.rows), math.sqrt(10.0 / args.sup_rows)

    def fn(p, b):
        return lambda xx: functional_call(net, (p, b), (xx,))

    def dense_res(p, b, xi, f, a, gi):
        P, Pd = torch.func.jvp(fn(p, b), (xi,), (f,))
        return pdre_rho(P, Pd, a, gi, Q)[iu[0], iu[1]] * w

    def dense_sup(p, b, xi, t, nm):
        return (fn(p, b)(xi) - t)[iu[0], iu[1]] * w / nm

    dense = DenseRows([ResidualBlock(dense_res, (x, fx, Ax, G), s_res),
                       ResidualBlock(dense_sup, (xs, Pi, norm), s_sup)])
    fact = FactoredRows(net, [
        FactoredBlock(lambda P, Pd, a, gi: pdre_rho(P, Pd, a, gi, Q)[iu[0], iu[1]] * w,
                      x, fx, (Ax, G), s_res),
        FactoredBlock(lambda P, Pd, t, nm: (P - t)[iu[0], iu[1]] * w / nm, xs, None,
                      (Pi, norm), s_sup)])
    named = list(net.named_parameters())
    names = [k for k, _ in named]
    params = {k: p.detach() for k, p in named}
    bufs = dict(net.named_buffers())
    out = {}
    with torch.no_grad():
        for label, rows in (("dense", dense), ("factored", fact)):
            out[label] = rows.linearize(params, bufs, names, torch.float32)
            out[label + "_s"] = _best(
                lambda rows=rows: rows.linearize(params, bufs, names, torch.float32), args.repeat)
        K = out["dense"].K
        diff = float((out["factored"].K - K).abs().max()) / float(K.abs().max())
        eye = torch.eye(K.shape[0], dtype=K.dtype)
        chol_s = _best(lambda: torch.linalg.cholesky(K + 1e-4 * float(K.diagonal().mean()) * eye),
                       args.repeat)
    n_w = sum(p.numel() for _, p in named)
    print(f"LM linearization, {K.shape[0]} rows x {n_w} weights (float32 Gram):")
    print(f"  dense    {out['dense_s']:.3f} s")
    ratio = out["dense_s"] / out["factored_s"]
    print(f"  factored {out['factored_s']:.3f} s   ratio dense/factored {ratio:.2f}"
          f"   max |K_f - K_d| / max |K_d| = {diff:.1e}")
    print(f"  Cholesky of K + lambda I: {chol_s:.3f} s")

    # ---- Adam iteration on the residual, float32, batch 1000
    net32 = InfoInvNet(2, vdp.domain, hidden=(64, 64, 64), ref=S_VDP, anchor=[0.0, 0.0]).float()
    xb = x.float()
    fb, Ab, Gb = (t.float() for t in (fx, Ax, G))
    Qf = Q.float()
    opt = torch.optim.Adam(net32.parameters(), lr=1e-5)

    def adam(use_hand):
        opt.zero_grad(set_to_none=True)
        P, Pd = net32.jvp(xb, fb) if use_hand else torch.func.jvp(net32, (xb,), (fb,))
        loss = pdre_rho(P, Pd, Ab, Gb, Qf).square().sum((-1, -2)).mean()
        loss.backward()
        opt.step()

    t_jvp = _best(lambda: [adam(False) for _ in range(50)], args.repeat) / 50
    t_hand = _best(lambda: [adam(True) for _ in range(50)], args.repeat) / 50
    print("Adam iteration on the residual (batch 1000, float32):")
    print(f"  torch.func.jvp {1e3 * t_jvp:.2f} ms   InfoInvNet.jvp {1e3 * t_hand:.2f} ms   "
          f"ratio {t_jvp / t_hand:.2f}")


if __name__ == "__main__":
    main()
