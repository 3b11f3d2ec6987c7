"""Known inputs: the learned observers of forced plants against the EKF, and what the input
path costs and buys.

For each ``--run DIR`` (a ``kkl-casadi run`` of a system with inputs, e.g. ``forced_vdp`` or
``quadtank_pumps``), all on the run's own protocol (100 trajectories, seed of the run), prints

* **input on** — Test M / Test W RMSE, settled and diverged for every observer under the
  protocol's multisine (the run's ``metrics.json``), and best learned KKL / EKF;
* **constant input** — the same observers on the same initial states with ``u`` held at the
  centre of ``input_domain`` (u = 0 for forced Van der Pol): the unforced reference;
* **input speed** — Test M RMSE / EKF of ``pgain`` (the quasi-static gain ``P̂⁻¹(x̂, u)``
  of stage 1, learned with the input frozen) and of the learned KKL observers under
  multisines whose frequencies are scaled by 0 (constant), 0.2, 1 and 5: the cost of
  neglecting ``u̇`` grows with the input's speed where it matters;
* **ℓ_pde at a frozen vs a varying input** — the stage-2 fit of a static ``T̂(x)`` on the
  training box: on samples with ``u`` at the centre of U only, and on ``domain × U``.

With ``--injection`` also ``kkl_opt_latent`` of the first run trained with ``(y, u)`` through
the NodeREN's tanh layer (``affine_injection=False``) against the run's affine injection.

With ``--exo DIR`` (a run of ``forced_vdp_exo``, the exosystem workaround for one sinusoid)
also a side-by-side on that sinusoid ``u = a sin(ωt + φ)`` (random φ per trajectory, Test M
and W): the direct-input observers of the first ``--run`` with ``u``, the exosystem
observers with ``y`` only (started from the input's true phase, which a user of a known input
knows), RMSE over the two plant states.

Run:  python benchmarks/bench_inputs.py --run runs/forced_vdp [--run runs/quadtank_pumps]
      [--exo runs/forced_vdp_exo] [--injection]
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from kkl_casadi.evaluation.inputs import Constant, Multisine
from kkl_casadi.evaluation.metrics import evaluate_observers, observer_metrics
from kkl_casadi.evaluation.plant import (draw_initial_states, input_seed, n_steps_for,
                                         noise_seed, simulate_plant)
from kkl_casadi.job.pipeline import EVAL
from kkl_casadi.kkl import evaluate_losses
from kkl_casadi.riccati.view import joint_domain
from kkl_casadi.sampling import uniform_points
from kkl_casadi.seeding import generator

from common import (LEARNED, add_run_argument, arguments, baselines, best_over_yardstick,
                    format_ratio, load_learned, load_run, load_stage1, observer_rows,
                    rmse_cell)

DT, HORIZON = 0.01, 30.0


def _load(out: Path):
    run = load_run(out, need_metrics=True)
    info = load_stage1(out)
    observers = load_learned(out, run.system, LEARNED)
    observers.update(baselines(run.system, info, run.Q, run.R))
    return run.metrics, run.system, info, observers, run.R


def _over_ekf(block: dict, test: str, names) -> str:
    """Test ``test`` RMSE of the best of ``names`` (picked on Test M) over the yardstick's, by
    the one divergence rule of benchmarks/common.py."""
    return format_ratio(best_over_yardstick(block, test, learned=names, pick="M"))


def _table(title: str, block: dict, names) -> None:
    print(f"\n{title}")
    observer_rows(block, names, 16)
    r = best_over_yardstick(block, "M", LEARNED)
    if r["best"] is None:
        print("best learned: none has a finite Test-M RMSE")
        return
    print(f"best learned: {r['best']}, Test M / yardstick ({r['yardstick']}) = "
          f"{format_ratio(r)}; Test W / yardstick = {_over_ekf(block, 'W', LEARNED)}")


def _forced(out: Path) -> tuple:
    m, system, info, observers, R = _load(out)
    seed, n_traj = m["seed"], EVAL[m["preset"]]["n_traj"]
    names = [n for n in (*LEARNED, "pgain", "ekf") if n in observers]
    print(f"\n=== {system.name} (nx={system.nx}, ny={system.ny}, nu={system.nu}; "
          f"{m['preset']} preset, seed {seed}, {n_traj} trajectories)")
    _table("input on (the protocol's multisine; the run's metrics.json):", m["evaluation"],
           names)
    lo, hi = (np.asarray(b, float) for b in system.input_domain)
    uc = 0.5 * (lo + hi)
    ev = evaluate_observers(system, {n: observers[n] for n in names}, test=("M", "W"),
                            seed=seed, n_traj=n_traj, progress=False, keep_trajectories=False,
                            u=Constant(tuple(uc)))
    _table(f"constant input u = {uc.tolist()} (the centre of input_domain):", ev.block, names)
    print("\ninput speed: Test M RMSE / EKF's under the multisine with its frequencies "
          "scaled by s (s = 0: the constant input above)")
    head = f"{'s':>5s} {'EKF RMSE':>9s}" + "".join(f" {n:>15s}" for n in names if n != "ekf")
    print(head)
    base = Multisine()
    for s in (0.0, 0.2, 1.0, 5.0):
        blk = ev.block if s == 0 else evaluate_observers(
            system, {n: observers[n] for n in names}, test="M", seed=seed, n_traj=n_traj,
            progress=False, keep_trajectories=False,
            u=Multisine(freqs=tuple(s * f for f in base.freqs))).block
        print(f"{s:5g} {rmse_cell(blk['M']['ekf']):>9s}"
              + "".join(f" {_over_ekf(blk, 'M', [n]):>15s}" for n in names if n != "ekf"))
    # ℓ_pde of a static T̂(x): at the centre input only, and over the whole input box
    g = generator(seed, offset=424242)
    box = joint_domain(system)
    xi = uniform_points(4096, box, g, torch.float64)
    xi_c = xi.clone()
    xi_c[:, system.nx:] = torch.as_tensor(uc)
    print("\nℓ_pde (mean |∂T̂/∂x f(x, u) − φ̂(T̂(x), h(x, u), u)|², 4096 held-out samples): "
          "u at the centre of U | u uniform in U")
    for n in LEARNED:
        obs = observers[n]
        a = evaluate_losses(obs, info, R, xi_c)["l_pde"]
        b = evaluate_losses(obs, info, R, xi)["l_pde"]
        print(f"{n:16s} {a:10.3g} | {b:10.3g}")
    return m, system, observers, info, R


def _injection(out: Path, observers: dict, system, info, R, seed: int, n_traj: int) -> None:
    """``kkl_opt_latent`` with (y, u) through the NodeREN's tanh layer (D₁₂ free) against
    the run's affine injection: ℓ_pde at u_c / over U, Test M / Test W over the EKF's."""
    from kkl_casadi.kkl import train_observer
    run = load_run(out, need_metrics=True)
    tanh, _ = train_observer(system, info, run.Q, run.R, variant="kkl_opt_latent",
                             preset=run.preset, seed=seed, out=out / "injection_tanh",
                             progress=False, options={"affine_injection": False})
    obs = {"affine (y, u)": observers["kkl_opt_latent"], "tanh (y, u)": tanh,
           "ekf": observers["ekf"]}
    g = generator(seed, offset=424242)
    xi = uniform_points(4096, joint_domain(system), g, torch.float64)
    xc = xi.clone()
    lo, hi = (np.asarray(b, float) for b in system.input_domain)
    xc[:, system.nx:] = torch.as_tensor(0.5 * (lo + hi))
    ev = evaluate_observers(system, obs, test=("M", "W"), seed=seed, n_traj=n_traj,
                            progress=False, keep_trajectories=False)
    print(f"\ninjection of (y, u) into φ̂ ({system.name}, kkl_opt_latent): ℓ_pde u_c | over U, "
          "Test M and Test W RMSE / EKF's")
    for name in ("affine (y, u)", "tanh (y, u)"):
        a = evaluate_losses(obs[name], info, R, xc)["l_pde"]
        b = evaluate_losses(obs[name], info, R, xi)["l_pde"]
        rm = [format_ratio(best_over_yardstick(ev.block, t, learned=[name])) for t in ("M", "W")]
        print(f"{name:14s} {a:10.3g} | {b:10.3g}   M {rm[0]}   W {rm[1]}")


def _exo(direct: dict, forced_system, out: Path, seed: int, n_traj: int) -> None:
    from kkl_casadi.systems.catalogue import forced_van_der_pol_exo
    _, exo_system, _, exo_obs, _ = _load(out)
    ref = forced_van_der_pol_exo()
    if exo_system.fingerprint != ref.fingerprint:
        print(f"\n{out} is not a run of the catalogue's forced_vdp_exo; skipped")
        return
    omega = 2 * math.pi * 0.11
    amp = 0.9
    n_steps = n_steps_for(DT, HORIZON)
    x0, xhat0 = draw_initial_states(forced_system, n_traj, seed)
    phase = 2 * math.pi * torch.rand(n_traj, generator=generator(input_seed(seed)),
                                     dtype=torch.float64)
    t = torch.arange(n_steps, dtype=torch.float64) * DT
    u = (amp * torch.sin(omega * t[None, :] + phase[:, None]))[..., None]
    w0 = torch.stack([amp * torch.sin(phase), amp * torch.cos(phase)], -1)
    print(f"\n=== direct input vs exosystem on u = {amp} sin({omega:.4f} t + φ) "
          f"({n_traj} trajectories, RMSE over x₁, x₂ in [15, 30] s)")
    print(f"{'observer':28s} {'Test M':>9s} {'Test W':>9s} {'div M':>6s} {'div W':>6s}")
    rows: dict = {}
    for test in ("M", "W"):
        plant = simulate_plant(forced_system, x0, test, dt=DT, horizon=HORIZON,
                               seed=noise_seed(seed, test), u=u)
        for n in ("kkl_opt", "kkl_opt_latent", "pgain", "ekf"):
            with torch.no_grad():
                xd = direct[n].simulate(plant.y, xhat0, DT, u=u)
                xe = exo_obs[n].simulate(plant.y, torch.cat([xhat0, w0], -1), DT)
            for label, xh in ((f"{n} (direct u)", xd), (f"{n} (exosystem)", xe[..., :2])):
                rows.setdefault(label, {})[test] = observer_metrics(
                    plant.x, xh, plant.t, t_window=(15.0, 30.0), n_boot=10, seed=seed)
    for label, r in rows.items():
        print(f"{label:28s} {rmse_cell(r['M']):>9s} {rmse_cell(r['W']):>9s} "
              f"{r['M']['diverged']:6d} {r['W']['diverged']:6d}")


def main(argv=None) -> int:
    ap = arguments(__doc__)
    add_run_argument(ap, action="append", required=True,
                     help="run directory of a system with inputs (repeatable)")
    ap.add_argument("--exo", type=Path, default=None,
                    help="run directory of forced_vdp_exo (compared with the first --run)")
    ap.add_argument("--injection", action="store_true",
                    help="also train kkl_opt_latent of the first --run with (y, u) through "
                         "the tanh layer (into RUN/injection_tanh) and compare")
    a = ap.parse_args(argv)
    first = None
    for out in a.run:
        res = _forced(out)
        first = first or res
    if a.injection:
        m, system, observers, info, R = first
        _injection(a.run[0], observers, system, info, R, m["seed"],
                   EVAL[m["preset"]]["n_traj"])
    if a.exo is not None:
        m, system, observers, _, _ = first
        if system.name != "forced_vdp":
            print("\n--exo compares with a forced_vdp run: give it as the first --run")
        else:
            _exo(observers, system, a.exo, m["seed"], EVAL[m["preset"]]["n_traj"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
