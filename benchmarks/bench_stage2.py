"""Stage-2 benchmarks: step time, measurement injection, the linear oracle, losses reached.

Run (one heavy job at a time on shared machines)::

    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py step
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py injection [--preset quick]
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py oracle [--preset quick]
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py losses [--preset quick]
        [--stage1 const|smoke|quick|paper|'runs/bench_{system}_quick'] [--R 1 0.01]
        [--variants opt,opt_latent] [--set '{"iters": 4000}']
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py gain --preset paper \
        --stage1 'runs/bench_{system}_paper' --R 1 --w-gain 0 10 --seeds 0 1 --threads 2
    python benchmarks/bench_stage2.py where --run runs/plants/rossler
    python benchmarks/bench_stage2.py restarts --run runs/plants/lorenz
    flock /tmp/kkl_cpu.lock python benchmarks/bench_stage2.py polish --systems duffing \
        --stage1 'runs/bench_seeds/{system}/seed_1' --seeds 1 2 \
        --polish '{"lm_steps": 150, "lm_points": 200}' '{"lm_steps": 600, "lm_points": 50}'

``injection``: VdP, variant ``opt`` trained with affine injection (D₁₂ = 0) and with y through
the nonlinearity (D₁₂ free, the authors' choice); Test M (v ~ N(0, 0.5²), 100 trajectories,
30 s, RMSE over t ∈ [15, 30] s) at dt = 0.01 and 0.001, with an EKF (same Q, R, S(0) = I) as a
yardstick. ``oracle``: a linear plant with nz = 4; for both ℓ_opt forms, the relative error of
Ψ̂_KKL against K_opt C (linear_check's K_opt = P⁻¹CᵀR⁻¹ from the ARE), the transversal leak
|ψ̂ (I − ∂T̂/∂x ∂τ̂/∂z)| / |ψ̂ ∂T̂/∂x ∂τ̂/∂z| and the local steady-state error covariance of
the observer (Lyapunov equation of the linearised latent error) against Kalman's S.
The stage-1 P̂⁻¹ is, by default (``--stage1 const``), the constant ARE solution at the
equilibrium (exact for the linear plant, a proxy for VdP); ``--stage1 smoke|quick|paper`` trains
it with ``kkl_casadi.riccati.train_info``; a directory pattern containing ``{system}`` reuses
the P̂⁻¹ of a pipeline run (``DIR/stage1`` or ``DIR/compare_R/stage1``, whichever was trained
with ``--R``).
``gain``: ``kkl_opt_latent`` trained with each ``--w-gain`` (weight of the measurement-gain
term of the latent ℓ_opt, :func:`kkl_casadi.kkl.losses.kkl_losses`) and stage-2 ``--seeds`` on
one stage-1 P̂⁻¹, Test-M RMSE against the EKF and a noise-free run.
``polish``: ``kkl_opt_latent`` trained with each ``--polish`` setting of the Levenberg–Marquardt
polish (JSON overrides of the preset) and stage-2 ``--seeds`` on one stage-1 P̂⁻¹, scored
against the EKF on **validation** trajectories: 50 per test, seed ``--val-seed`` (default 9001),
never a run seed, so the test trajectories of the runs stay untouched by the choice; ``N|x0``
is the noise-free test with both observers started at the true state (the maps' bias alone).
``where``: for the observers of a pipeline run (``--run DIR``), the fit and the conditioning
of the maps on two sets of states: along noise-free trajectories from the init box (after
5 s) and uniform in the domain (the training distribution unless ``traj_fraction`` > 0).
Per set: the relative ℓ_pde (mean |∂T̂/∂x f − φ̂(T̂, h)|² / mean |∂T̂/∂x f|²), ℓ_inv, and the
medians of σ_min(∂T̂/∂x) and ‖∂τ̂/∂z‖₂ (how much τ̂ amplifies a latent error).
``restarts``: for a pipeline run trained with ``restarts`` > 1 (``--run DIR``), every restart
of every variant on the validation trajectories above (seed ``--val-seed``), beside the score
that chose among them (docs/design.md §8) and which was kept.
``step`` also times one full training step (ℓ_pde + ℓ_inv + ℓ_opt, backward, Adam) at batch
1 000, and the same step with ``l_pde_state`` (the option ``w_pde_state``) added. Numbers
are printed; nothing is timed in tests.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from scipy import linalg

from kkl_casadi import systems
from kkl_casadi.riccati import ConstantInfoInv as ConstInfo
from linear_check import solve_filter_are
from kkl_casadi.integrate import rk4_step
from kkl_casadi.kkl import PRESETS, KKLObserver, build_model, train_observer

D64 = torch.float64


def are_S(A, C, Q, R):
    """Kalman covariance S of the filter ARE (linear_check, python-control)."""
    return solve_filter_are(A, C, Q, R).S


def stage1(sysm, R, how):
    if "{system}" in how:  # stage-1 networks of a pipeline run: DIR/stage1 (the run's R) and
        # DIR/compare_R/stage1 (the §6.3 comparison weight), picked by the R they record
        from kkl_casadi import load_info_inv
        run = Path(how.format(system=sysm.name))
        for sub in ("stage1", "compare_R/stage1"):
            net = load_info_inv(run / sub / "info_inv.pt")
            if np.allclose(np.asarray(net.meta["R"], float), np.atleast_2d(R)):
                return net
        raise FileNotFoundError(f"no stage-1 network with R={R} under {run}")
    if how == "const":
        A0, C0 = sysm.linearize(np.zeros(sysm.nx))
        return ConstInfo(are_S(A0, C0, np.eye(sysm.nx), np.atleast_2d(R)))
    from kkl_casadi.riccati import train_info
    net, _ = train_info(sysm, 1.0, R, preset=how, seed=0, progress=False)
    return net


# --------------------------------------------------------------------------------------------
def bench_step(args):
    sysm = systems.van_der_pol()
    for preset in ("quick", "paper"):
        cfg = dict(PRESETS[preset])
        g = torch.Generator().manual_seed(0)
        model = build_model(2, 1, sysm.domain, cfg, "noderen", g,
                            x_ref=torch.rand(256, 2, generator=g))
        obs = KKLObserver(model, "kkl_opt", system=sysm)
        B = 1000
        z = model.T(torch.rand(B, 2, generator=g)).detach()
        y = torch.randn(B, 1, generator=g)
        fun = obs._fun()
        with torch.no_grad():
            for _ in range(20):
                rk4_step(fun, z, y, 0.01)
            n = 200
            t = time.perf_counter()
            for _ in range(n):
                z = rk4_step(fun, z, y, 0.01)
            step = (time.perf_counter() - t) / n
            # full observer step incl. x̂ = τ̂(z)
            t = time.perf_counter()
            yy = torch.randn(B, 100, 1, generator=g)
            obs.simulate(yy, torch.rand(B, 2, generator=g), 0.01)
            sim = (time.perf_counter() - t) / 100
        xh = torch.rand(B, 2, generator=g) * 2 - 1
        obs.psi_kkl(xh)  # warm-up (first torch.func call)
        t = time.perf_counter()
        obs.psi_kkl(xh)
        tpsi = time.perf_counter() - t
        # one training step (ℓ_pde + ℓ_inv + ℓ_opt, backward, Adam) at the same batch, with a
        # stage-1 network of the default size as the frozen P̂⁻¹
        from kkl_casadi.riccati import InfoInvNet
        from kkl_casadi.kkl.model import _Cast
        from kkl_casadi.kkl.train import _Ctx
        from kkl_casadi.kkl import sample_ball
        ts = sysm.to_torch()
        ctx = _Ctx(model, ts, _Cast(InfoInvNet(2, sysm.domain)), torch.eye(1), "paper")
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        xb = (torch.rand(B, 2, generator=g) * 2 - 1) * 2
        e = sample_ball(B, obs.nz, 0.1, g).float()
        from kkl_casadi.kkl import kkl_losses

        def reference_losses(x, e, l_opt, m=model, ts=ts, ctx=ctx):
            """The same loss through plain autograd: vmap(jacrev) of the neuron loop."""
            mats = m.phi.matrices()

            def phi(zz, y_in):
                return m.phi.apply(mats, zz, y_in)
            return kkl_losses(m.T, m.tau, phi, ts.f, ts.h, ts.A, ts.C, ctx.info, ctx.R_inv,
                              x, e, l_opt=l_opt)
        # the same step with ℓ_pde in the state's units added (w_pde_state > 0)
        ctx_state = _Ctx(model, ts, _Cast(InfoInvNet(2, sysm.domain)), torch.eye(1), "paper",
                         pde_state=True)
        times = {}
        for key, fn, lo in (("opt", ctx.losses, "paper"), ("plain", ctx.losses, None),
                            ("ref", reference_losses, "paper"),
                            ("state", ctx_state.losses, "paper")):
            for k in range(13):
                if k == 3:
                    t = time.perf_counter()
                ls = fn(xb, e, l_opt=lo)
                loss = sum(ls.values())
                opt.zero_grad()
                loss.backward()
                opt.step()
            times[key] = (time.perf_counter() - t) / 10
        print(f"[step] preset={preset} nz={obs.nz} nq={cfg['nq']} hidden={cfg['hidden']}x"
              f"{cfg['layers']} batch={B} threads={torch.get_num_threads()}: RK4 step "
              f"{step * 1e3:.2f} ms, simulate per step {sim * 1e3:.2f} ms (target <= 25 ms, "
              f"authors' ~50 ms), psi_kkl(1000) {tpsi * 1e3:.1f} ms; training step "
              f"with l_opt {times['opt'] * 1e3:.1f} ms (plain-autograd reference "
              f"{times['ref'] * 1e3:.1f} ms, ratio {times['opt'] / times['ref']:.2f}), without "
              f"l_opt {times['plain'] * 1e3:.1f} ms, with l_opt and l_pde_state "
              f"{times['state'] * 1e3:.1f} ms (ratio {times['state'] / times['opt']:.2f})")


# --------------------------------------------------------------------------------------------
def vdp_plant(B, dt, horizon, seed, sig_v=0.5):
    """RK4 VdP plant, Test M: y_k = x1(t_k) + v_k (closed form f, independent of the export)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-2.0, -3.0], dtype=D64), torch.tensor([2.0, 3.0], dtype=D64)
    x = lo + (hi - lo) * torch.rand(B, 2, generator=g, dtype=D64)
    xh0 = lo + (hi - lo) * torch.rand(B, 2, generator=g, dtype=D64)

    def f(x, u):
        return torch.stack([x[:, 1], (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0]], -1)
    K = int(round(horizon / dt))
    xs, ys = [x], []
    for _ in range(K):
        ys.append(x[:, :1] + sig_v * torch.randn(B, 1, generator=g, dtype=D64))
        x = rk4_step(f, x, None, dt)
        xs.append(x)
    return torch.stack(xs, 1), torch.stack(ys, 1), xh0


def ekf(y, xh0, dt, R):
    """Continuous-time EKF for VdP (Q = I, R, S(0) = I), RK4 on (x̂, S), y held per step."""
    B = y.shape[0]
    Rinv = 1.0 / R

    def fun(s, yk):
        x, S = s[:, :2], s[:, 2:].reshape(B, 2, 2)
        A = torch.zeros(B, 2, 2, dtype=D64)
        A[:, 0, 1] = 1.0
        A[:, 1, 0] = -2 * x[:, 0] * x[:, 1] - 1
        A[:, 1, 1] = 1 - x[:, 0] ** 2
        C = torch.tensor([[1.0, 0.0]], dtype=D64)
        fx = torch.stack([x[:, 1], (1 - x[:, 0] ** 2) * x[:, 1] - x[:, 0]], -1)
        K = S @ C.T * Rinv
        dx = fx + (K @ (yk - x[:, :1]).unsqueeze(-1)).squeeze(-1)
        dS = A @ S + S @ A.transpose(1, 2) + torch.eye(2, dtype=D64) - K @ C @ S
        return torch.cat([dx, dS.reshape(B, 4)], -1)
    s = torch.cat([xh0, torch.eye(2, dtype=D64).reshape(1, 4).expand(B, 4)], -1)
    out = [s[:, :2]]
    for k in range(y.shape[1]):
        s = rk4_step(fun, s, y[:, k], dt)
        out.append(s[:, :2])
    return torch.stack(out, 1)


def rmse(xh, x, dt):
    k0 = int(round(15.0 / dt))
    err = ((xh[:, k0:] - x[:, k0:]) ** 2).sum(-1)
    return float(torch.sqrt(torch.nan_to_num(err, nan=1e6).mean()))


def bench_injection(args):
    sysm = systems.van_der_pol()
    info = stage1(sysm, 1.0, args.stage1)
    obs = {}
    for aff in (True, False):
        t = time.perf_counter()
        o, m = train_observer(sysm, info, 1.0, 1.0, variant="opt", preset=args.preset, seed=0,
                              progress=False, config={"affine_injection": aff})
        obs[aff] = o
        print(f"[injection] trained affine_injection={aff}: l_pde={m['l_pde']:.3e} "
              f"l_inv={m['l_inv']:.3e} l_opt={m['l_opt']:.3e} l_opt_rel={m['l_opt_rel']:.3f} "
              f"({time.perf_counter() - t:.0f} s)")
    res = {}
    for dt in (0.01, 0.001):
        x, y, xh0 = vdp_plant(100, dt, 30.0, seed=1)
        row = {"ekf": rmse(ekf(y, xh0, dt, 1.0), x, dt)}
        for aff, o in obs.items():
            row["affine" if aff else "D12"] = rmse(o.simulate(y.float(), xh0.float(), dt)
                                                   .double(), x, dt)
        res[dt] = row
        print(f"[injection] Test M dt={dt}: RMSE " + ", ".join(f"{k}={v:.4f}"
                                                             for k, v in row.items()))
    print("[injection] " + json.dumps({str(k): v for k, v in res.items()}))


# --------------------------------------------------------------------------------------------
def bench_oracle(args):
    A = np.array([[0.0, 1.0], [-1.0, -0.5]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.eye(2), np.array([[1.0]])
    sysm = systems.linear(A, C)
    S = are_S(A, C, Q, R)
    K = S @ C.T @ np.linalg.inv(R)
    try:  # linear_check's K_opt (python-control based) against scipy's
        from linear_check.riccati import solve_filter_are
        sol = solve_filter_are(A, C, Q, R)
        print(f"[oracle] linear_check K_opt vs scipy: {np.abs(sol.K_opt - K).max():.2e}")
        K, S = np.asarray(sol.K_opt, float), np.asarray(sol.S, float)
    except ImportError as exc:  # pragma: no cover
        print(f"[oracle] linear_check not available ({exc}); using scipy")
    KC = K @ C
    print(f"[oracle] A-KC eigenvalues {np.linalg.eigvals(A - KC).round(4).tolist()}, "
          f"K_opt={K.ravel().round(5).tolist()}, Kalman S trace={np.trace(S):.4f}")
    g = torch.Generator().manual_seed(9)
    xs = (torch.rand(500, 2, generator=g, dtype=D64) * 2 - 1) * 1.6
    for variant in ("opt", "opt_latent", "contract", "heuristic"):
        t = time.perf_counter()
        o, m = train_observer(sysm, ConstInfo(S), Q, R, variant=variant, preset=args.preset,
                              seed=0, progress=False,
                              config={"nz": 4, "dtype": "float64", **args.overrides})
        Psi = o.psi_kkl(xs).detach().numpy()
        rel = np.linalg.norm(Psi - KC, axis=(1, 2)) / np.linalg.norm(KC)
        # leak and local covariance at the equilibrium
        x0 = torch.zeros(1, 2, dtype=D64)
        from kkl_casadi.kkl import psi_latent
        ts = sysm.to_torch()
        mats = o.model.phi.matrices()

        def phi(z, y, mats=mats, o=o):
            return o.model.phi.apply(mats, z, y)
        psi, parts = psi_latent(o.model.T, o.model.tau, phi, ts.A, ts.h, x0, return_parts=True)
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
        print(f"[oracle] {variant:10s} nz=4: |Psi_KKL - K C|/|K C| mean={rel.mean():.4f} "
              f"max={rel.max():.4f}; leak={leak:.4f}; tr(cov)/tr(S_kalman)={ratio:.4f} "
              f"(cov eig {np.linalg.eigvalsh(cov).round(4).tolist()} vs S eig "
              f"{np.linalg.eigvalsh(S).round(4).tolist()}); l_pde={m['l_pde']:.2e} "
              f"l_inv={m['l_inv']:.2e} l_opt_rel={m['l_opt_rel']:.4f} "
              f"({time.perf_counter() - t:.0f} s)")


# --------------------------------------------------------------------------------------------
def bench_losses(args):
    for name in args.systems:
        sysm = systems.get_system(name)
        for R in args.R:
            how = args.stage1
            if how == "const" and name == "duffing":
                how = "smoke"  # linearisation at 0 not detectable: no ARE proxy
            try:
                info = stage1(sysm, R, how)
            except Exception as exc:  # pragma: no cover
                print(f"[losses] {name} R={R}: stage 1 failed ({exc})")
                continue
            for variant in args.variants.split(","):
                t = time.perf_counter()
                _, m = train_observer(sysm, info, 1.0, R, variant=variant,
                                      preset=args.preset, seed=0, progress=False,
                                      config=args.overrides or None)
                print(f"[losses] {name} R={R:g} stage1={how} {variant}: l_pde={m['l_pde']:.3e} "
                      f"l_inv={m['l_inv']:.3e} l_opt={m['l_opt']:.3e} "
                      f"l_opt_rel={m['l_opt_rel']:.4f} train={m['train_seconds']:.0f} s "
                      f"({time.perf_counter() - t:.0f} s)")


def _score_opt_latent(tag, sysm, info, R, settings, args, tests, names, truth=False, **val):
    """Train ``kkl_opt_latent`` with each override dict of ``settings`` and each stage-2 seed of
    ``args.seeds`` on the fixed stage-1 ``info``; print its RMSE on ``tests`` (whose blocks
    are named ``names``) over the EKF's with the same Q, R, and the losses reached.  With
    ``truth``, also the noise-free RMSE of both started at the true state (``N|x0``: the bias
    of the maps alone, no initial error to forget)."""
    from kkl_casadi.evaluation.metrics import evaluate_observers
    from kkl_casadi.evaluation.baselines import EKF
    from kkl_casadi.evaluation.plant import draw_initial_states
    ekf = EKF(sysm, 1.0, R)
    ref = evaluate_observers(sysm, {"ekf": ekf}, test=tests, progress=False, **val).block
    at_x0 = {}
    if truth:
        x0, _ = draw_initial_states(sysm, val["n_traj"], val["seed"])
        at_x0 = dict(val, test=("N",), x0=x0, xhat0=x0.clone(), progress=False)
        names = tuple(names) + ("N|x0",)
        ref["N|x0"] = evaluate_observers(sysm, {"ekf": ekf}, **at_x0).block["N"]
    print(f"[{tag}] {sysm.name} R={R:g} stage1={args.stage1}"
          + (f", validation seed {val['seed']}" if "seed" in val else "") + ": ekf "
          + ", ".join(f"{n} {ref[n]['ekf']['rmse']:.4f}" for n in names))
    for over in settings:
        for seed in args.seeds:
            t = time.perf_counter()
            obs, m = train_observer(sysm, info, 1.0, R, variant="opt_latent",
                                    preset=args.preset, seed=seed, progress=False,
                                    config=dict(args.overrides, **over))
            e = evaluate_observers(sysm, {"k": obs}, test=tests, progress=False, **val).block
            if truth:
                e["N|x0"] = evaluate_observers(sysm, {"k": obs}, **at_x0).block["N"]
            ratios = ", ".join(f"{n} {e[n]['k']['rmse']:.4f} (/ ekf "
                               f"{e[n]['k']['rmse'] / ref[n]['ekf']['rmse']:.3f})"
                               for n in names)
            print(f"[{tag}] {sysm.name} {json.dumps(over)} seed={seed}: {ratios}, gain_rel "
                  f"{m['gain_rel']:.2e}, l_pde {m['l_pde']:.2e}, l_inv {m['l_inv']:.2e}, "
                  f"l_opt {m['l_opt']:.2e}, l_opt_rel {m['l_opt_rel']:.3f}, train "
                  f"{m['train_seconds']:.0f} s ({time.perf_counter() - t:.0f} s)", flush=True)


def bench_gain(args):
    """kkl_opt_latent against w_gain (the measurement-gain term of the latent ℓ_opt) and the
    stage-2 seed, on a fixed stage-1 P̂⁻¹; Test M and a noise-free run (v = w = 0: what is left
    is the bias of ℓ_pde / ℓ_inv and the zero-order hold), EKF as the yardstick."""
    from kkl_casadi.evaluation.plant import TEST_M, NoiseSpec
    clean = NoiseSpec("N0", 0.0, 0.0, description="noise-free")
    for name in args.systems:
        sysm = systems.get_system(name)
        R = args.R[0]
        info = stage1(sysm, R, args.stage1)
        _score_opt_latent("gain", sysm, info, R, [{"w_gain": w} for w in args.w_gain], args,
                          (TEST_M, clean), ("M", "N0"))


def bench_polish(args):
    """The LM polish settings of kkl_opt_latent, scored on validation trajectories."""
    settings = [json.loads(p) for p in args.polish]
    for name in args.systems:
        sysm = systems.get_system(name)
        R = args.R[0]
        info = stage1(sysm, R, args.stage1)
        _score_opt_latent("polish", sysm, info, R, settings, args, ("M", "N"), ("M", "N"),
                          truth=True, n_traj=50, seed=args.val_seed)


def bench_where(args):
    """Where the maps of a run fit, and how well conditioned they are (see the docstring)."""
    from torch.func import jacrev, vmap
    from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
    from kkl_casadi.kkl import VARIANTS, load_observer
    run = Path(args.run)
    spec = json.loads((run / "run.json").read_text())["system"]
    sysm = systems.get_system(spec)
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
    for v in VARIANTS:
        p = run / "stage2" / f"observer_{v}.pt"
        if not p.is_file():
            continue
        m = load_observer(p, sysm).model.double()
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
            print(f"{VARIANTS[v]['name']:16s} {name:10s} {rel:10.2e} {r_state:11.2e} "
                  f"{float(inv):9.2e} "
                  f"{float(smin):13.3g} {float(amp):9.3g}", flush=True)


def bench_restarts(args):
    """Every restart of a pipeline run (``--run DIR``, trained with ``restarts`` > 1) on
    validation trajectories (``--val-seed``), beside the score that chose among them."""
    from kkl_casadi.evaluation.baselines import EKF
    from kkl_casadi.evaluation.metrics import evaluate_observers
    from kkl_casadi.kkl import VARIANTS, load_observer
    run = Path(args.run)
    spec = json.loads((run / "run.json").read_text())
    sysm = systems.get_system(spec["system"])
    R = np.asarray(spec["R"], float)
    val = dict(n_traj=50, seed=args.val_seed)
    ref = evaluate_observers(sysm, {"ekf": EKF(sysm, np.asarray(spec["Q"], float), R)},
                             test=("M", "N"), progress=False, **val).block
    print(f"[restarts] {sysm.name} run {run}, validation seed {args.val_seed}: ekf M "
          f"{ref['M']['ekf']['rmse']:.4f}, N {ref['N']['ekf']['rmse']:.4f}")
    for v in VARIANTS:
        js = run / "stage2" / f"stage2_{v}.json"
        if not js.is_file() or "restart" not in json.loads(js.read_text()):
            continue
        info = json.loads(js.read_text())["restart"]
        obs = {f"r{r}": load_observer(run / "stage2" / f"restarts_{v}" / f"r{r}" /
                                      f"observer_{v}.pt", sysm)
               for r in range(len(info["seeds"]))}
        e = evaluate_observers(sysm, obs, test=("M", "N"), progress=False, **val).block
        for r, name in enumerate(obs):
            ratio = {t: e[t][name]["rmse"] / ref[t]["ekf"]["rmse"] for t in ("M", "N")}
            print(f"[restarts] {VARIANTS[v]['name']} restart {r} (seed {info['seeds'][r]})"
                  f"{' kept' if r == info['chosen'] else '     '}: {info['select']} score "
                  f"{info['score'][r]:.4e}, M {e['M'][name]['rmse']:.4f} (/ ekf "
                  f"{ratio['M']:.3f}), N {e['N'][name]['rmse']:.4f} (/ ekf {ratio['N']:.3f}), "
                  f"diverged M {e['M'][name]['diverged']}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=["step", "injection", "oracle", "losses", "gain", "polish",
                                     "where", "restarts", "all"])
    ap.add_argument("--run", default=None, help="where: a pipeline run directory")
    ap.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    ap.add_argument("--stage1", default="const",
                    help="const | smoke | quick | paper (train it), or a run directory pattern "
                         "such as 'runs/bench_{system}_quick' (reuse a pipeline run's P̂⁻¹)")
    ap.add_argument("--R", type=float, nargs="+", default=[1.0, 1e-2], help="losses: weights")
    ap.add_argument("--systems", nargs="+", default=["vdp", "duffing"], help="losses: systems")
    ap.add_argument("--variants", default="opt,opt_latent")
    ap.add_argument("--w-gain", type=float, nargs="+", default=[0.0, 10.0],
                    help="gain: values of w_gain")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="gain: stage-2 seeds")
    ap.add_argument("--polish", nargs="+", default=['{"lm_steps": 150, "lm_points": 200}',
                                                    '{"lm_steps": 600, "lm_points": 50}'],
                    metavar="JSON", help="polish: LM settings to compare")
    ap.add_argument("--val-seed", type=int, default=9001,
                    help="polish: seed of the validation trajectories (not a run seed)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", default=None, metavar="JSON",
                    help="stage-2 config overrides for oracle/losses, e.g. '{\"iters\": 4000}'")
    args = ap.parse_args()
    args.overrides = json.loads(args.set) if args.set else {}
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    parts = ["step", "injection", "oracle", "losses"] if args.part == "all" else [args.part]
    for p in parts:
        {"step": bench_step, "injection": bench_injection, "oracle": bench_oracle,
         "losses": bench_losses, "gain": bench_gain, "polish": bench_polish,
         "restarts": bench_restarts, "where": bench_where}[p](args)


if __name__ == "__main__":
    main()
