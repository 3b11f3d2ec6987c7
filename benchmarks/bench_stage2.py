"""Stage-2 benchmarks: step time, the linear oracle, losses reached, where a run's maps fit.

Run (one heavy job at a time on shared machines)::

    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py step
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py oracle [--preset quick]
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py losses [--preset quick]
        [--stage1 const|smoke|quick|paper|'runs/bench_{system}_quick'] [--R 1 0.01]
        [--variants kkl_opt,kkl_opt_latent] [--set '{"iters": 4000}']
    python benchmarks/bench_stage2.py where --run runs/plants/rossler

``step``: one RK4 step of the latent dynamics and one observer step (with x̂ = τ̂(z)) at batch
1 000, ``psi_kkl`` at 1 000 points, and one full training step (ℓ_pde + ℓ_inv + ℓ_opt,
backward, Adam) at batch 1 000 as training computes it
(:class:`kkl_casadi.kkl.LossContext`), beside the same loss through plain autograd, without
ℓ_opt, and with ``l_pde_state`` (the option ``w_pde_state``) added; quick and paper
architectures on VdP.
``oracle``: a linear plant with nz = 4; for every variant, the relative error of Ψ̂_KKL against
K_opt C (linear_check's K_opt = P⁻¹CᵀR⁻¹ from the ARE, checked against scipy's), the
transversal leak |ψ̂ (I − ∂T̂/∂x ∂τ̂/∂z)| / |ψ̂ ∂T̂/∂x ∂τ̂/∂z| and the local steady-state error
covariance of the observer (Lyapunov equation of the linearised latent error) against
Kalman's S.
``losses``: the losses each variant reaches, per system and R. The stage-1 P̂⁻¹ is, by default
(``--stage1 const``), the constant ARE solution at the equilibrium (exact for the linear plant,
a proxy for VdP); ``--stage1 smoke|quick|paper`` trains it with
``kkl_casadi.riccati.train_info_inv``; a directory pattern containing ``{system}`` reuses the
P̂⁻¹ of a pipeline run (``DIR/stage1`` or ``DIR/compare_R/stage1``, whichever was trained with
``--R``).
``where``: for the observers of a pipeline run (``--run DIR``), the fit and the conditioning
of the maps on two sets of states: along noise-free trajectories from the init box (after
5 s) and uniform in the domain (the training distribution unless ``traj_fraction`` > 0).
Per set: the relative ℓ_pde (mean |∂T̂/∂x f − φ̂(T̂, h)|² / mean |∂T̂/∂x f|²), ℓ_inv, and the
medians of σ_min(∂T̂/∂x) and ‖∂τ̂/∂z‖₂ (how much τ̂ amplifies a latent error).

The screenings that chose the measurement injection, ``w_gain``, the LM polish settings and
the restart score are ``benchmarks/experiments/bench_stage2_screens.py``.  Numbers are
printed; nothing is timed in tests.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from scipy import linalg

from kkl_casadi import systems
from kkl_casadi.integrate import rk4_step
from kkl_casadi.kkl import KKLObserver, LossContext, build_model, train_observer
from kkl_casadi.options import resolve_stage2_options
from kkl_casadi.riccati import ConstantInfoInv
from linear_check import solve_filter_are

from common import (STAGE2_VARIANTS, load_learned, load_run, parse_stage2_arguments,
                    stage1_info_inv, stage2_arguments, timed)

D64 = torch.float64


# --------------------------------------------------------------------------------------------
def bench_step(args):
    from kkl_casadi.kkl import kkl_losses, sample_ball
    from kkl_casadi.kkl.model import Cast
    from kkl_casadi.riccati import InfoInvNet
    sysm = systems.van_der_pol()
    for preset in ("quick", "paper"):
        cfg = resolve_stage2_options(preset)
        g = torch.Generator().manual_seed(0)
        model = build_model(2, 1, sysm.domain, cfg, "noderen", g,
                            x_ref=torch.rand(256, 2, generator=g))
        obs = KKLObserver(model, "kkl_opt", system=sysm)
        B = 1000
        z = model.T(torch.rand(B, 2, generator=g)).detach()
        y = torch.randn(B, 1, generator=g)
        mats = model.phi.matrices()

        def fun(zz, yy, mats=mats, m=model):
            return m.phi.apply(mats, zz, yy)
        with torch.no_grad():
            for _ in range(20):
                rk4_step(fun, z, y, 0.01)
            n = 200
            with timed() as t:
                for _ in range(n):
                    z = rk4_step(fun, z, y, 0.01)
            step = t.seconds / n
            # full observer step incl. x̂ = τ̂(z)
            with timed() as t:
                yy = torch.randn(B, 100, 1, generator=g)
                obs.simulate(yy, torch.rand(B, 2, generator=g), 0.01)
            sim = t.seconds / 100
        xh = torch.rand(B, 2, generator=g) * 2 - 1
        obs.psi_kkl(xh)  # warm-up (first torch.func call)
        with timed() as t:
            obs.psi_kkl(xh)
        tpsi = t.seconds
        # one training step (ℓ_pde + ℓ_inv + ℓ_opt, backward, Adam) at the same batch, with a
        # stage-1 network of the default size as the frozen P̂⁻¹ (float64, cast as training does)
        ts = sysm.to_torch()
        ctx = LossContext(model, ts, Cast(InfoInvNet(2, sysm.domain)), torch.eye(1), "paper")
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        xb = (torch.rand(B, 2, generator=g) * 2 - 1) * 2
        e = sample_ball(B, obs.nz, 0.1, g).float()

        def reference_losses(x, e, l_opt, m=model, ts=ts, ctx=ctx):
            """The same loss through plain autograd: vmap(jacrev) of the neuron loop."""
            mats = m.phi.matrices()

            def phi(zz, y_in):
                return m.phi.apply(mats, zz, y_in)
            return kkl_losses(m.T, m.tau, phi, ts.f, ts.h, ts.A, ts.C, ctx.info, ctx.R_inv,
                              x, e, l_opt=l_opt)
        # the same step with ℓ_pde in the state's units added (w_pde_state > 0)
        ctx_state = LossContext(model, ts, Cast(InfoInvNet(2, sysm.domain)), torch.eye(1),
                                "paper", pde_state=True)

        def train_step(fn, lo, xb=xb, e=e, opt=opt):
            ls = fn(xb, e, l_opt=lo)
            loss = sum(ls.values())
            opt.zero_grad()
            loss.backward()
            opt.step()
        times = {}
        for key, fn, lo in (("opt", ctx.losses, "paper"), ("plain", ctx.losses, None),
                            ("ref", reference_losses, "paper"),
                            ("state", ctx_state.losses, "paper")):
            for _ in range(3):   # warm-up
                train_step(fn, lo)
            with timed() as t:
                for _ in range(10):
                    train_step(fn, lo)
            times[key] = t.seconds / 10
        print(f"[step] preset={preset} nz={obs.nz} nq={cfg['nq']} hidden={cfg['hidden']}x"
              f"{cfg['layers']} batch={B} threads={torch.get_num_threads()}: RK4 step "
              f"{step * 1e3:.2f} ms, simulate per step {sim * 1e3:.2f} ms (target <= 25 ms, "
              f"authors' ~50 ms), psi_kkl(1000) {tpsi * 1e3:.1f} ms; training step "
              f"with l_opt {times['opt'] * 1e3:.1f} ms (plain-autograd reference "
              f"{times['ref'] * 1e3:.1f} ms, ratio {times['opt'] / times['ref']:.2f}), without "
              f"l_opt {times['plain'] * 1e3:.1f} ms, with l_opt and l_pde_state "
              f"{times['state'] * 1e3:.1f} ms (ratio {times['state'] / times['opt']:.2f})")


# --------------------------------------------------------------------------------------------
def bench_oracle(args):
    from kkl_casadi.kkl import psi_latent
    A = np.array([[0.0, 1.0], [-1.0, -0.5]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.eye(2), np.array([[1.0]])
    sysm = systems.linear(A, C)
    # linear_check's K_opt (python-control based) against scipy's
    S_scipy = linalg.solve_continuous_are(A.T, C.T, Q, R)
    sol = solve_filter_are(A, C, Q, R)
    K, S = np.asarray(sol.K_opt, float), np.asarray(sol.S, float)
    print(f"[oracle] linear_check K_opt vs scipy: "
          f"{np.abs(K - S_scipy @ C.T @ np.linalg.inv(R)).max():.2e}")
    KC = K @ C
    print(f"[oracle] A-KC eigenvalues {np.linalg.eigvals(A - KC).round(4).tolist()}, "
          f"K_opt={K.ravel().round(5).tolist()}, Kalman S trace={np.trace(S):.4f}")
    g = torch.Generator().manual_seed(9)
    xs = (torch.rand(500, 2, generator=g, dtype=D64) * 2 - 1) * 1.6
    for variant in STAGE2_VARIANTS:
        with timed() as clock:
            o, m = train_observer(sysm, ConstantInfoInv(S), Q, R, variant=variant,
                                  preset=args.preset, seed=0, progress=False,
                                  options={"nz": 4, "dtype": "float64", **args.overrides})
            Psi = o.psi_kkl(xs).detach().numpy()
            rel = np.linalg.norm(Psi - KC, axis=(1, 2)) / np.linalg.norm(KC)
            # leak and local covariance at the equilibrium
            x0 = torch.zeros(1, 2, dtype=D64)
            ts = sysm.to_torch()
            mats = o.model.phi.matrices()

            def phi(z, y, mats=mats, o=o):
                return o.model.phi.apply(mats, z, y)
            psi, parts = psi_latent(o.model.T, o.model.tau, phi, ts.A, ts.h, x0,
                                    return_parts=True)
            psi = psi[0].detach().numpy()
            JT, Jtau = parts["JT"][0].detach().numpy(), parts["Jtau"][0].detach().numpy()
            Pt = JT @ Jtau
            leak = np.linalg.norm(psi @ (np.eye(4) - Pt)) / np.linalg.norm(psi @ Pt)
            z0 = parts["z0"][0].detach()
            y0 = torch.zeros(1, dtype=D64)
            Jz = torch.autograd.functional.jacobian(lambda z, y0=y0: phi(z, y0), z0).numpy()
            Jy = torch.autograd.functional.jacobian(lambda y, z0=z0: phi(z0, y), y0).numpy()
            W = Jy @ R @ Jy.T + JT @ Q @ JT.T
            Sig = linalg.solve_continuous_lyapunov(Jz, -W)
            cov = Jtau @ Sig @ Jtau.T
            ratio = np.trace(cov) / np.trace(S)
        print(f"[oracle] {variant:14s} nz=4: |Psi_KKL - K C|/|K C| mean={rel.mean():.4f} "
              f"max={rel.max():.4f}; leak={leak:.4f}; tr(cov)/tr(S_kalman)={ratio:.4f} "
              f"(cov eig {np.linalg.eigvalsh(cov).round(4).tolist()} vs S eig "
              f"{np.linalg.eigvalsh(S).round(4).tolist()}); l_pde={m['l_pde']:.2e} "
              f"l_inv={m['l_inv']:.2e} l_opt_rel={m['l_opt_rel']:.4f} "
              f"({clock.seconds:.0f} s)")


# --------------------------------------------------------------------------------------------
def bench_losses(args):
    for name in args.systems:
        sysm = systems.get_system(name)
        for R in args.R:
            how = args.stage1
            if how == "const" and name == "duffing":
                how = "smoke"  # linearisation at 0 not detectable: no ARE proxy
            try:
                info = stage1_info_inv(sysm, R, how)
            except Exception as exc:  # pragma: no cover
                print(f"[losses] {name} R={R}: stage 1 failed ({exc})")
                continue
            for variant in args.variants.split(","):
                with timed() as clock:
                    _, m = train_observer(sysm, info, 1.0, R, variant=variant,
                                          preset=args.preset, seed=0, progress=False,
                                          options=args.overrides or None)
                print(f"[losses] {name} R={R:g} stage1={how} {variant}: l_pde={m['l_pde']:.3e} "
                      f"l_inv={m['l_inv']:.3e} l_opt={m['l_opt']:.3e} "
                      f"l_opt_rel={m['l_opt_rel']:.4f} train={m['train_seconds']:.0f} s "
                      f"({clock.seconds:.0f} s)")


# --------------------------------------------------------------------------------------------
def bench_where(args):
    """Where the maps of a run fit, and how well conditioned they are (see the docstring)."""
    from torch.func import jacrev, vmap

    from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
    if args.run is None:
        raise SystemExit("where: give the run directory with --run DIR")
    run = Path(args.run)
    sysm = load_run(run).system
    x0 = draw_initial_states(sysm, 20, args.val_seed)[0]
    tr = simulate_plant(sysm, x0, "N", horizon=30.0, seed=args.val_seed)
    X = tr.x[:, 500:, :].reshape(-1, sysm.nx)[::7]
    lo, hi = (torch.as_tensor(np.asarray(b, float), dtype=D64) for b in sysm.domain)
    g = torch.Generator().manual_seed(args.val_seed)
    U = lo + (hi - lo) * torch.rand(X.shape[0], sysm.nx, generator=g, dtype=D64)
    ts = sysm.to_torch()
    ilo, ihi = (torch.as_tensor(np.asarray(b, float), dtype=D64) for b in sysm.init_box)
    inside = ((X >= ilo) & (X <= ihi)).all(-1).double().mean()
    share = float(torch.prod((ihi - ilo) / (hi - lo)))
    print(f"[where] {sysm.name} run {run}: {X.shape[0]} trajectory states (20 trajectories, "
          f"t >= 5 s) and as many uniform ones; {100 * float(inside):.0f} % of the trajectory "
          f"states lie in the init box, {100 * share:.1f} % of the domain's volume")
    print(f"{'observer':16s} {'states':10s} {'l_pde rel':>10s} {'l_pde_state':>11s} "
          f"{'l_inv':>9s} {'sig_min dT/dx':>13s} {'|dtau/dz|':>9s}")
    for v, obs in load_learned(run, sysm, STAGE2_VARIANTS, missing_ok=True).items():
        m = obs.model.double()
        mats = m.phi.matrices()
        for name, P in (("trajectory", X), ("uniform", U)):
            with torch.enable_grad():
                z = m.T(P)
                JT = vmap(jacrev(m.T))(P)
                Jtau = vmap(jacrev(m.tau))(z)
                dTf = (JT @ ts.f(P).unsqueeze(-1)).squeeze(-1)
                r = dTf - m.phi.apply(mats, z, ts.h(P))
                inv = ((m.tau(z) - P) ** 2).sum(-1).mean()
            r, dTf, JT, Jtau, inv = (t.detach() for t in (r, dTf, JT, Jtau, inv))
            rel = float((r ** 2).sum(-1).mean() / (dTf ** 2).sum(-1).mean())
            # ℓ_pde in the state's units (kkl_losses' l_pde_state)
            r_state = float(((Jtau @ r.unsqueeze(-1)).squeeze(-1) ** 2).sum(-1).mean())
            smin = torch.linalg.svdvals(JT)[:, -1].median()
            amp = torch.linalg.matrix_norm(Jtau, 2).median()
            print(f"{v:16s} {name:10s} {rel:10.2e} {r_state:11.2e} "
                  f"{float(inv):9.2e} "
                  f"{float(smin):13.3g} {float(amp):9.3g}", flush=True)


PARTS = {"step": bench_step, "oracle": bench_oracle, "losses": bench_losses,
         "where": bench_where}


def main():
    ap = stage2_arguments(__doc__, [*PARTS, "all"], "where: a pipeline run directory")
    ap.add_argument("--R", type=float, nargs="+", default=[1.0, 1e-2], help="losses: weights")
    ap.add_argument("--systems", nargs="+", default=["vdp", "duffing"], help="losses: systems")
    ap.add_argument("--variants", default="kkl_opt,kkl_opt_latent", help="losses: variants")
    ap.add_argument("--val-seed", type=int, default=9001,
                    help="where: seed of the trajectories and uniform states (not a run seed)")
    args = parse_stage2_arguments(
        ap, "stage-2 options for oracle/losses, e.g. '{\"iters\": 4000}'")
    parts = ["step", "oracle", "losses"] if args.part == "all" else [args.part]
    for p in parts:
        PARTS[p](args)


if __name__ == "__main__":
    main()
