"""Plant simulation of the evaluation: the compiled CasADi interval against the torch loop.

Run::

    python benchmarks/bench_plant.py [--systems vdp lorenz quadtank vdp_chain4] [--n-traj 300]

For each plant, the standard protocol's grid (dt 0.01, 30 s, 10 RK4 substeps per sample; a
plant's own protocol where it carries one) and ``--n-traj`` initial states of its box
(``n_traj`` 300 = the three tests of a run stacked), Test W (process noise), it times
:func:`~kkl_casadi.evaluation.plant.simulate_plant` with ``engine="torch"`` (the exported
torch modules stepped in Python, one torch thread) and ``engine="casadi"`` (one sample
interval JIT-compiled by CasADi from the system's expressions; its compilation timed apart,
the first call of a process), and prints both, their ratio and the largest relative
difference of the states (the same RK4 steps: float64 rounding).
"""

from __future__ import annotations

from kkl_casadi.evaluation import plant as plant_mod
from kkl_casadi.evaluation.plant import draw_initial_states, simulate_plant
from kkl_casadi.evaluation.inputs import Multisine
from kkl_casadi.options.protocol import Protocol
from kkl_casadi.systems import get_system

from common import arguments, pin_threads, timed


def main(argv=None) -> None:
    ap = arguments(__doc__, seed=0, threads=1)
    ap.add_argument("--systems", nargs="+", default=["vdp", "lorenz", "quadtank", "vdp_chain4"])
    ap.add_argument("--n-traj", type=int, default=300)
    args = ap.parse_args(argv)
    pin_threads(args.threads)
    print(f"{'plant':<18} {'nx':>3} {'steps':>6} {'torch s':>8} {'compile s':>9} "
          f"{'casadi s':>8} {'ratio':>6} {'max rel diff':>12}")
    for name in args.systems:
        s = get_system(name)
        p = Protocol.from_dict(getattr(s, "protocol", None) or {})
        x0, _ = draw_initial_states(s, args.n_traj, args.seed)
        u = None
        if s.nu:
            u = Multisine().sample(s, args.n_traj, round(p.horizon / p.dt) + 1, p.dt,
                                   seed=args.seed)
        kw = dict(dt=p.dt, horizon=p.horizon, seed=args.seed, u=u, substeps=p.plant_substeps,
                  warn_left=False)
        with timed() as t_torch:
            ref = simulate_plant(s, x0, "W", engine="torch", **kw)
        plant_mod._INTERVALS.clear()   # the compilation timed alone, as a first call pays it
        with timed() as t_comp:
            plant_mod._compiled_interval(s, p.dt / p.plant_substeps, p.plant_substeps,
                                         required=True)
        with timed() as t_cas:
            new = simulate_plant(s, x0, "W", engine="casadi", **kw)
        diff = float((new.x - ref.x).abs().max() / ref.x.abs().max())
        print(f"{name:<18} {s.nx:>3} {ref.n_steps:>6} {t_torch.seconds:>8.2f} "
              f"{t_comp.seconds:>9.2f} {t_cas.seconds:>8.2f} "
              f"{t_torch.seconds / t_cas.seconds:>6.1f} {diff:>12.1e}")


if __name__ == "__main__":
    main()
