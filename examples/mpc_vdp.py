"""Output-feedback MPC on Van der Pol with the exported KKL observer, all in CasADi.

The plant is the Van der Pol oscillator with an input on the second state,

    ẋ₁ = x₂,   ẋ₂ = μ(1 − x₁²) x₂ − x₁ + u,   y = x₁ + v,   μ = 1,

sampled every dt = 0.01 s with measurement noise v ~ N(0, σ²): y_k = x₁(t_k) + v_k.  A
model-predictive controller built with ``casadi.Opti`` (multiple shooting, RK4, horizon N
control intervals of Ts = 0.1 s, |u| ≤ u_max) steers it from its limit cycle to the origin.
It is fed four ways, each estimate at t_k from y_0 … y_k (the sample alignment of the
evaluation, docs/design.md):

* ``true state``: the state itself (the reference);
* ``kkl``: x̂ of the learned KKL observer of the unforced plant (system ``vdp``), as exported
  by ``kkl-casadi export`` and loaded with ``casadi.Function.load`` (``z = T(x̂₀)`` at t_0,
  then at each later sample ``z = step(z, y_{k-1}, y_k, dt)``; ``x̂_k = tau(z)``): torch is not
  used in the loop;
* ``kkl (input)``: x̂ of the input-aware KKL observer ``ż = φ̂(z, y, u)`` learned on
  ``forced_vdp`` (the same plant, |u| ≤ 1 as input), exported the same way and stepped with
  the MPC's input held over the interval, ``z = step(z, y_{k-1}, y_k, u_{k-1}, dt)``;
* ``ekf``: x̂_{k|k} of the sampled-data EKF
  (:func:`kkl_casadi.torch_to_casadi.ekf_step_function`: the update with y_k, then the
  prediction to t_{k+1} with the input u_k held), which uses the model *with* the input.

Phase 1 (``--t-warm`` seconds, u = 0): the plant is the autonomous system the observer was
trained for, and both observers converge from x̂₀ = 0.  Phase 2 (``--t-final`` seconds): the
MPC acts; the closed-loop cost ∫ |x|² + ρu² dt of phase 2 and the estimation error are printed.

What to expect: the ``kkl`` observer was trained for the autonomous plant ẋ = f(x) and sees
only y — it does not know u.  While the controller acts, the plant leaves the trajectories of
f that the observer's latent dynamics encode, so its estimate is biased exactly when u is
large; the EKF, which uses the model with u, has no such bias, and neither should
``kkl (input)``, which is told u.

Run:  python examples/mpc_vdp.py [--export DIR --export-u DIR | --preset quick --work DIR]
      [--t-final 10]

Without ``--export`` / ``--export-u`` the observers are trained (stage 1 and the
``kkl_opt_latent`` variant, the given preset, in ``WORK/vdp`` and ``WORK/forced_vdp``; loaded
from there when already trained) and exported with :func:`kkl_casadi.job.export_run`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import casadi as ca
import numpy as np

from kkl_casadi.job import export_run
from kkl_casadi.torch_to_casadi import ekf_step_function
from kkl_casadi.storage import atomic_write_json
from kkl_casadi.systems import get_system

B_INPUT = np.array([[0.0], [1.0]])   # u enters the second state


def train_and_export(preset: str, work: Path, seed: int = 0, system_name: str = "vdp") -> Path:
    """Train stage 1 and the kkl_opt_latent observer of ``system_name`` into ``work`` (a run
    folder), export.

    A stage whose result is already in ``work`` (its metrics file is written last) is loaded,
    not resumed: resuming a finished stage 1 recomputes its metrics.
    """
    from kkl_casadi.kkl import train_observer
    from kkl_casadi.riccati import load_info_inv, train_info_inv

    system = get_system(system_name)
    if (work / "stage1" / "stage1.json").is_file():
        info = load_info_inv(work / "stage1", expect={"fingerprint": system.fingerprint})
    else:
        info, _ = train_info_inv(system, 1.0, 1.0, preset=preset, seed=seed, out=work / "stage1",
                             progress=False)
    if not (work / "stage2" / "stage2_kkl_opt_latent.json").is_file():
        train_observer(system, info, 1.0, 1.0, variant="kkl_opt_latent", preset=preset,
                       seed=seed, out=work / "stage2", progress=False)
    atomic_write_json(work / "run.json", {
        "system": system_name, "system_name": system.name, "fingerprint": system.fingerprint,
        "preset": preset, "seed": seed, "Q": np.eye(2), "R": np.eye(1), "compare_R": False})
    return Path(export_run(work, variant="kkl_opt_latent", out=work / "export")["out"])


def load_exported(folder: Path) -> tuple[dict, dict]:
    """The exported functions, with plain CasADi, and their metadata."""
    meta = json.loads((folder / "observer.json").read_text())
    fns = {k: ca.Function.load(str(folder / f"{k}.casadi")) for k in ("T", "step", "tau")}
    return fns, meta


def controlled_plant(system) -> ca.Function:
    """``(x, u, h) -> x⁺``: one RK4 step of ẋ = f(x) + B u with u held."""
    x, u, h = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("h")

    def f(xx):
        return system.f(xx) + ca.mtimes(ca.DM(B_INPUT), u)

    k1 = f(x)
    k2 = f(x + 0.5 * h * k1)
    k3 = f(x + 0.5 * h * k2)
    k4 = f(x + h * k3)
    return ca.Function("plant", [x, u, h], [x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)])


def build_mpc(plant: ca.Function, N: int, Ts: float, u_max: float, rho: float,
              w_terminal: float) -> ca.Function:
    """``(x_meas, X_guess, U_guess) -> (u0, X, U)``: the MPC of the module docstring."""
    opti = ca.Opti()
    X = opti.variable(2, N + 1)
    U = opti.variable(1, N)
    x_meas = opti.parameter(2)
    opti.subject_to(X[:, 0] == x_meas)
    n_sub = 2
    cost = 0
    for i in range(N):
        xi = X[:, i]
        for _ in range(n_sub):
            xi = plant(xi, U[:, i], Ts / n_sub)
        opti.subject_to(X[:, i + 1] == xi)
        cost += Ts * (ca.sumsqr(X[:, i]) + rho * U[:, i] ** 2)
    cost += w_terminal * ca.sumsqr(X[:, N])
    opti.subject_to(opti.bounded(-u_max, U, u_max))
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False, "error_on_fail": False},
                {"print_level": 0, "sb": "yes", "max_iter": 200, "tol": 1e-8})
    return opti.to_function("mpc", [x_meas, X, U], [U[:, 0], X, U],
                            ["x_meas", "X_guess", "U_guess"], ["u0", "X", "U"])


def closed_loop(feedback: str, obs: dict, meta: dict, ekf: ca.Function, plant: ca.Function,
                mpc: ca.Function, args, N: int, obs_u: dict) -> dict:
    """Warm-up (u = 0) then MPC; the estimate of ``feedback`` closes the loop."""
    dt = float(meta["dt"])
    n_sub = int(round(args.Ts / dt))
    n_warm = int(round(args.t_warm / dt))
    n_ctrl = int(round(args.t_final / dt))
    rng = np.random.default_rng(args.seed)   # the same noise for every feedback
    v = args.sigma * rng.standard_normal(n_warm + n_ctrl)
    x = np.array([1.0, 1.0])
    xhat0 = np.asarray(meta["xhat0_default"], float)
    z = obs["T"](xhat0)
    zu = obs_u["T"](xhat0)
    xp, Sp = ca.DM(xhat0), ca.DM.eye(2)     # the EKF's prediction at t_k (at t_0: the prior)
    Xg, Ug = ca.DM.zeros(2, N + 1), ca.DM.zeros(1, N)
    u, cost, errs, errs_warm, us = 0.0, 0.0, [], [], []
    n_tail = min(n_warm, int(round(2.0 / dt)))   # the last 2 s of the warm-up
    t0 = time.perf_counter()
    y_prev = None
    for k in range(n_warm + n_ctrl):
        y = x[0] + v[k]                      # y_k arrives at t_k; u is still u_{k-1}
        if k > 0:                            # the observers' step over [t_{k-1}, t_k]
            z = obs["step"](z, y_prev, y, dt)
            zu = obs_u["step"](zu, y_prev, y, u, dt)
        # the EKF: the update with y_k (h does not see u, so x̂_{k|k} holds whatever u is
        # passed), the prediction with u held over [t_k, t_{k+1}]
        xf, _, xp_next, Sp_next = ekf(xp, Sp, y, u, dt)
        xh_kkl = np.asarray(obs["tau"](z)).ravel()
        xh_ekf = np.asarray(xf).ravel()
        xh_u = np.asarray(obs_u["tau"](zu)).ravel()
        xhat = {"true state": x, "kkl": xh_kkl, "kkl (input)": xh_u, "ekf": xh_ekf}[feedback]
        control = k >= n_warm
        if not control and k >= n_warm - n_tail:
            errs_warm.append(np.linalg.norm(xhat - x))
        if control and (k - n_warm) % n_sub == 0:
            u0, Xg, Ug = mpc(xhat, Xg, Ug)
            u_new = float(u0)
            Xg = ca.horzcat(Xg[:, 1:], Xg[:, -1])   # shift the guess for the next solve
            Ug = ca.horzcat(Ug[:, 1:], Ug[:, -1])
            if u_new != u:   # the EKF's prediction with the input now held
                _, _, xp_next, Sp_next = ekf(xp, Sp, y, u_new, dt)
            u = u_new
        if control:
            cost += dt * (float(x @ x) + args.rho * u * u)
            errs.append(np.linalg.norm(xhat - x))
            us.append(abs(u))
        xp, Sp, y_prev = xp_next, Sp_next, y
        x = np.asarray(plant(x, u, dt)).ravel()
    return {"cost": cost, "est_rmse": float(np.sqrt(np.mean(np.square(errs)))),
            "est_rmse_warm": float(np.sqrt(np.mean(np.square(errs_warm)))) if errs_warm
            else float("nan"),
            "final_norm": float(np.linalg.norm(x)), "u_max_used": float(max(us)),
            "seconds": time.perf_counter() - t0}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--export", type=Path, help="folder written by `kkl-casadi export` (vdp)")
    p.add_argument("--export-u", type=Path,
                   help="the same for the input-aware observer (a forced_vdp run)")
    p.add_argument("--preset", default="quick", help="training preset without --export")
    p.add_argument("--work", type=Path, default=Path("runs/mpc_vdp"),
                   help="run folder for training without --export")
    p.add_argument("--t-warm", type=float, default=5.0, help="seconds with u = 0 first")
    p.add_argument("--t-final", type=float, default=10.0, help="seconds under MPC")
    p.add_argument("--Ts", type=float, default=0.1, help="control interval (s)")
    p.add_argument("--horizon", type=int, default=20, help="MPC horizon (intervals)")
    p.add_argument("--u-max", type=float, default=1.0)
    p.add_argument("--rho", type=float, default=0.1, help="input weight")
    p.add_argument("--sigma", type=float, default=0.1, help="measurement noise std")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    folder = args.export or train_and_export(args.preset, args.work / "vdp")
    folder_u = args.export_u or train_and_export(args.preset, args.work / "forced_vdp",
                                                 system_name="forced_vdp")
    obs, meta = load_exported(folder)
    obs_u, meta_u = load_exported(folder_u)
    if meta_u.get("nu") != 1 or meta_u["system"] != "forced_vdp" or meta_u["dt"] != meta["dt"]:
        raise SystemExit(f"{folder_u} is not an export of a forced_vdp observer with dt = "
                         f"{meta['dt']}")
    system = get_system(meta["system_spec"] or "vdp")
    if system.fingerprint != meta["fingerprint"]:
        raise SystemExit(f"{folder} was exported for another model ({meta['system']})")
    ekf = ekf_step_function(system, meta["Q"], meta["R"], input_matrix=B_INPUT)
    plant = controlled_plant(system)
    mpc = build_mpc(plant, args.horizon, args.Ts, args.u_max, args.rho, w_terminal=10.0)
    print(f"observer: {meta['variant']} ({meta['preset']} preset) from {folder}; "
          f"dt = {meta['dt']}, MPC horizon {args.horizon} x {args.Ts} s, |u| <= {args.u_max}, "
          f"sigma_v = {args.sigma}")
    print("kkl sees only y (trained for u = 0); kkl (input) and the EKF are told u\n")
    res = {name: closed_loop(name, obs, meta, ekf, plant, mpc, args, args.horizon, obs_u)
           for name in ("true state", "kkl", "kkl (input)", "ekf")}
    ref = res["true state"]["cost"]
    print(f"{'MPC fed by':<12} {'closed-loop cost':>16} {'/ true':>7} {'RMSE u=0':>9} "
          f"{'RMSE MPC':>9} {'|x(T)|':>8} {'max|u|':>7} {'time [s]':>9}")
    for name, r in res.items():
        print(f"{name:<12} {r['cost']:16.4f} {r['cost'] / ref:7.3f} {r['est_rmse_warm']:9.4f} "
              f"{r['est_rmse']:9.4f} {r['final_norm']:8.4f} {r['u_max_used']:7.3f} "
              f"{r['seconds']:9.2f}")
    print("RMSE u=0: estimation error over the last 2 s of the warm-up (no input, the "
          "observer's\ntraining regime); RMSE MPC: over the controlled phase")
    return res


if __name__ == "__main__":
    main()
