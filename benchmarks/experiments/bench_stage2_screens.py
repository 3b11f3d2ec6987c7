"""Stage-2 screenings: measurement injection, ``w_gain``, LM polish settings, restart scores.

Historical studies (see ``README.md`` here), kept runnable; each answered one design question
of stage 2 and its result is in docs/results.md.

Run (one heavy job at a time on shared machines)::

    flock /tmp/kkl_cpu.lock python benchmarks/experiments/bench_stage2_screens.py injection \
        [--preset quick]
    flock /tmp/kkl_cpu.lock python benchmarks/experiments/bench_stage2_screens.py gain \
        --preset paper --stage1 'runs/bench_{system}_paper' --R 1 --w-gain 0 10 --seeds 0 1 \
        --threads 2
    flock /tmp/kkl_cpu.lock python benchmarks/experiments/bench_stage2_screens.py polish \
        --systems duffing --stage1 'runs/bench_seeds/{system}/seed_1' --seeds 1 2 \
        --polish '{"lm_steps": 150, "lm_points": 200}' '{"lm_steps": 600, "lm_points": 50}'
    python benchmarks/experiments/bench_stage2_screens.py restarts --run runs/plants/lorenz

``injection``: VdP, variant ``kkl_opt`` trained with affine injection (D₁₂ = 0) and with y
through the nonlinearity (D₁₂ free, the authors' choice); Test M (v ~ N(0, 0.5²), 100
trajectories, 30 s, RMSE over t ∈ [15, 30] s) at dt = 0.01 and 0.001, with an EKF (same Q, R,
S(0) = I) as a yardstick.
``gain``: ``kkl_opt_latent`` trained with each ``--w-gain`` (weight of the measurement-gain
term of the latent ℓ_opt, :func:`kkl_casadi.kkl.losses.kkl_losses`) and stage-2 ``--seeds`` on
one stage-1 P̂⁻¹, Test-M RMSE against the EKF and a noise-free run.
``polish``: ``kkl_opt_latent`` trained with each ``--polish`` setting of the Levenberg–Marquardt
polish (JSON options over the preset) and stage-2 ``--seeds`` on one stage-1 P̂⁻¹, scored
against the EKF on **validation** trajectories: 50 per test, seed ``--val-seed`` (default 9001),
never a run seed, so the test trajectories of the runs stay untouched by the choice; ``N|x0``
is the noise-free test with both observers started at the true state (the maps' bias alone).
``restarts``: for a pipeline run trained with ``restarts`` > 1 (``--run DIR``), every restart
of every variant on the validation trajectories above (seed ``--val-seed``), beside the score
that chose among them (docs/design.md §8) and which was kept.

The stage-1 P̂⁻¹ (``--stage1``) is as in ``benchmarks/bench_stage2.py``: ``const`` (the ARE
solution at the equilibrium), a preset name (trained here), or a run directory pattern with
``{system}``.  Ratios to the EKF follow the one divergence rule of ``benchmarks/common.py``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # benchmarks/common.py

from kkl_casadi import systems  # noqa: E402
from kkl_casadi.integrate import rk4_step  # noqa: E402
from kkl_casadi.kkl import train_observer  # noqa: E402
from kkl_casadi.kkl.checkpoint import observer_path, restarts_dir, stage2_json_path  # noqa: E402

from common import (LEARNED, best_over_yardstick, format_ratio, load_run,  # noqa: E402
                    merged, parse_stage2_arguments, rmse_cell, stage1_info_inv,
                    stage2_arguments, timed)

D64 = torch.float64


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
    """RMSE over t ∈ [15, 30] s (a NaN squared error counts as 1e6)."""
    k0 = int(round(15.0 / dt))
    err = ((xh[:, k0:] - x[:, k0:]) ** 2).sum(-1)
    return float(torch.sqrt(torch.nan_to_num(err, nan=1e6).mean()))


def bench_injection(args):
    sysm = systems.van_der_pol()
    info = stage1_info_inv(sysm, 1.0, args.stage1)
    obs = {}
    for aff in (True, False):
        with timed() as clock:
            o, m = train_observer(sysm, info, 1.0, 1.0, variant="kkl_opt", preset=args.preset,
                                  seed=0, progress=False, options={"affine_injection": aff})
        obs[aff] = o
        print(f"[injection] trained affine_injection={aff}: l_pde={m['l_pde']:.3e} "
              f"l_inv={m['l_inv']:.3e} l_opt={m['l_opt']:.3e} l_opt_rel={m['l_opt_rel']:.3f} "
              f"({clock.seconds:.0f} s)")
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
def _score_opt_latent(tag, sysm, info, R, settings, args, tests, names, truth=False, **val):
    """Train ``kkl_opt_latent`` with each options dict of ``settings`` and each stage-2 seed of
    ``args.seeds`` on the fixed stage-1 ``info``; print its RMSE on ``tests`` (whose blocks
    are named ``names``) over the EKF's with the same Q, R, and the losses reached.  With
    ``truth``, also the noise-free RMSE of both started at the true state (``N|x0``: the bias
    of the maps alone, no initial error to forget)."""
    from kkl_casadi.evaluation.baselines import EKF
    from kkl_casadi.evaluation.metrics import evaluate_observers
    from kkl_casadi.evaluation.plant import draw_initial_states
    ekf_obs = EKF(sysm, 1.0, R)
    ref = evaluate_observers(sysm, {"ekf": ekf_obs}, test=tests, progress=False, **val).block
    at_x0 = {}
    if truth:
        x0, _ = draw_initial_states(sysm, val["n_traj"], val["seed"])
        at_x0 = dict(val, test=("N",), x0=x0, xhat0=x0.clone(), progress=False)
        names = tuple(names) + ("N|x0",)
        ref["N|x0"] = evaluate_observers(sysm, {"ekf": ekf_obs}, **at_x0).block["N"]
    print(f"[{tag}] {sysm.name} R={R:g} stage1={args.stage1}"
          + (f", validation seed {val['seed']}" if "seed" in val else "") + ": ekf "
          + ", ".join(f"{n} {rmse_cell(ref[n]['ekf'])}" for n in names))
    for over in settings:
        for seed in args.seeds:
            with timed() as clock:
                obs, m = train_observer(sysm, info, 1.0, R, variant="kkl_opt_latent",
                                        preset=args.preset, seed=seed, progress=False,
                                        options=dict(args.overrides, **over))
                e = evaluate_observers(sysm, {"k": obs}, test=tests, progress=False,
                                       **val).block
                if truth:
                    e["N|x0"] = evaluate_observers(sysm, {"k": obs}, **at_x0).block["N"]
            blk = merged(ref, e)
            ratios = ", ".join(f"{n} {e[n]['k']['rmse']:.4f} (/ ekf "
                               f"{format_ratio(best_over_yardstick(blk, n, learned=['k']))})"
                               for n in names)
            print(f"[{tag}] {sysm.name} {json.dumps(over)} seed={seed}: {ratios}, gain_rel "
                  f"{m['gain_rel']:.2e}, l_pde {m['l_pde']:.2e}, l_inv {m['l_inv']:.2e}, "
                  f"l_opt {m['l_opt']:.2e}, l_opt_rel {m['l_opt_rel']:.3f}, train "
                  f"{m['train_seconds']:.0f} s ({clock.seconds:.0f} s)", flush=True)


def bench_gain(args):
    """kkl_opt_latent against w_gain (the measurement-gain term of the latent ℓ_opt) and the
    stage-2 seed, on a fixed stage-1 P̂⁻¹; Test M and a noise-free run (v = w = 0: what is left
    is the bias of ℓ_pde / ℓ_inv and the zero-order hold), EKF as the yardstick."""
    from kkl_casadi.evaluation.plant import TEST_M, NoiseSpec
    clean = NoiseSpec("N0", 0.0, 0.0, description="noise-free")
    for name in args.systems:
        sysm = systems.get_system(name)
        R = args.R[0]
        info = stage1_info_inv(sysm, R, args.stage1)
        _score_opt_latent("gain", sysm, info, R, [{"w_gain": w} for w in args.w_gain], args,
                          (TEST_M, clean), ("M", "N0"))


def bench_polish(args):
    """The LM polish settings of kkl_opt_latent, scored on validation trajectories."""
    settings = [json.loads(p) for p in args.polish]
    for name in args.systems:
        sysm = systems.get_system(name)
        R = args.R[0]
        info = stage1_info_inv(sysm, R, args.stage1)
        _score_opt_latent("polish", sysm, info, R, settings, args, ("M", "N"), ("M", "N"),
                          truth=True, n_traj=50, seed=args.val_seed)


# --------------------------------------------------------------------------------------------
def bench_restarts(args):
    """Every restart of a pipeline run (``--run DIR``, trained with ``restarts`` > 1) on
    validation trajectories (``--val-seed``), beside the score that chose among them."""
    from kkl_casadi.evaluation.baselines import EKF
    from kkl_casadi.evaluation.metrics import evaluate_observers
    from kkl_casadi.kkl import load_observer
    if args.run is None:
        raise SystemExit("restarts: give the run directory with --run DIR")
    run = load_run(args.run)
    sysm = run.system
    val = dict(n_traj=50, seed=args.val_seed)
    ref = evaluate_observers(sysm, {"ekf": EKF(sysm, run.Q, run.R)},
                             test=("M", "N"), progress=False, **val).block
    print(f"[restarts] {sysm.name} run {run.dir}, validation seed {args.val_seed}: ekf M "
          f"{rmse_cell(ref['M']['ekf'])}, N {rmse_cell(ref['N']['ekf'])}")
    stage2 = run.dir / "stage2"
    for v in LEARNED:
        js = stage2_json_path(stage2, v)
        if not js.is_file() or "restart" not in json.loads(js.read_text()):
            continue
        info = json.loads(js.read_text())["restart"]
        folder = restarts_dir(stage2, v)
        obs = {f"r{r}": load_observer(observer_path(folder / f"r{r}", v), sysm)
               for r in range(len(info["seeds"]))}
        e = merged(ref, evaluate_observers(sysm, obs, test=("M", "N"), progress=False,
                                           **val).block)
        for r, name in enumerate(obs):
            ratio = {t: format_ratio(best_over_yardstick(e, t, learned=[name]))
                     for t in ("M", "N")}
            print(f"[restarts] {v} restart {r} (seed {info['seeds'][r]})"
                  f"{' kept' if r == info['chosen'] else '     '}: {info['select']} score "
                  f"{info['score'][r]:.4e}, M {e['M'][name]['rmse']:.4f} (/ ekf "
                  f"{ratio['M']}), N {e['N'][name]['rmse']:.4f} (/ ekf {ratio['N']}), "
                  f"diverged M {e['M'][name]['diverged']}", flush=True)


PARTS = {"injection": bench_injection, "gain": bench_gain, "polish": bench_polish,
         "restarts": bench_restarts}


def main():
    ap = stage2_arguments(__doc__, PARTS, "restarts: a pipeline run directory")
    ap.add_argument("--R", type=float, nargs="+", default=[1.0, 1e-2],
                    help="gain, polish: the first is the weight")
    ap.add_argument("--systems", nargs="+", default=["vdp", "duffing"],
                    help="gain, polish: systems")
    ap.add_argument("--w-gain", type=float, nargs="+", default=[0.0, 10.0],
                    help="gain: values of w_gain")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="gain, polish: stage-2 seeds")
    ap.add_argument("--polish", nargs="+", default=['{"lm_steps": 150, "lm_points": 200}',
                                                    '{"lm_steps": 600, "lm_points": 50}'],
                    metavar="JSON", help="polish: LM settings to compare")
    ap.add_argument("--val-seed", type=int, default=9001,
                    help="polish, restarts: seed of the validation trajectories (not a run seed)")
    args = parse_stage2_arguments(
        ap, "stage-2 options for gain, polish, e.g. '{\"iters\": 4000}'")
    PARTS[args.part](args)


if __name__ == "__main__":
    main()
