"""Benchmark of the deployed observer (issue 20): one observer update at batch 1.

One update is ``z⁺ = step(z, y_prev, y, dt)`` (RK4 of φ̂ over one sample interval with y linear
from the previous sample to the new one, the scheme of the evaluation) and ``x̂⁺ = tau(z⁺)``,
timed five ways on the same observer (float64, one CPU thread unless ``--threads``):

* ``C``: the code of CasADi's code generator, ``cc -O2``, called in a loop by a C main;
* ``casadi.external``: the same compiled library loaded as a CasADi function, called from Python;
* ``CasADi SX``: the functions of :func:`kkl_casadi.to_casadi`, called from Python;
* ``torch``: the model's own step — :func:`kkl_casadi.integrate.rk4_step` (``u_next``: y
  linear over the step) of ``NodeREN.apply`` with the derived matrices computed once (as
  ``KKLObserver.simulate_latent`` does) and ``tau``, under ``no_grad``, in the model's dtype;
* the EKF steps in CasADi, in C and as SX from Python: the sampled-data EKF ``ekf``
  (:func:`kkl_casadi.torch_to_casadi.ekf_step_function`: the update with y_k and the
  prediction to t_{k+1}, Φ from the variational equation) and the continuous-time EKF
  ``ekf_ct`` (:func:`~kkl_casadi.torch_to_casadi.ekf_ct_step_function`, Riccati update
  included).

FLOPs per update: the arithmetic instructions of the SX functions (``n_instructions`` minus
inputs, outputs, constants and copies), tanh / exp / log1p counted as one each.  The observer is
the stage-2 architecture of a preset with untrained weights (CasADi folds away the products
with the exactly zero initial skip weights and biases, so a trained observer of the same
architecture counts more instructions), or a trained one with ``--run DIR``.  Times are
medians over ``--repeat`` blocks of ``--calls`` calls after a warm-up.  l4casadi is not timed:
the script reports whether it can be imported (it is built from source against libtorch).

Run:  python benchmarks/bench_deploy.py [--preset quick] [--run DIR --variant V] [--threads 1]
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
import torch

from kkl_casadi import to_casadi
from kkl_casadi.integrate import rk4_step
from kkl_casadi.kkl import KKLObserver, build_model, load_observer
from kkl_casadi.kkl.checkpoint import observer_path
from kkl_casadi.options import STAGE2_PRESETS, canonical_variant, resolve_stage2_options
from kkl_casadi.seeding import generator
from kkl_casadi.systems import get_system
from kkl_casadi.torch_to_casadi import ekf_ct_step_function, ekf_step_function, find_c_compiler

from common import add_run_argument, arguments, median_per_call, pin_threads

DT = 0.01
_NOT_OPS = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_ASSIGN}
_TRANSCENDENTAL = {ca.OP_TANH, ca.OP_EXP, ca.OP_LOG, ca.OP_LOG1P, ca.OP_SIN, ca.OP_COS,
                   ca.OP_SQRT}

_BENCH_C = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "bench_fns.h"

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char **argv) {
  long calls = atol(argv[1]);
  int repeat = atoi(argv[2]);
  static double z[NZ], z1[NZ], xh[NX], x[NX], x1[NX], S[NX * NX], S1[NX * NX], ys[1025];
  static double xf[NX], Sf[NX * NX];
  static casadi_int iw[1 << 16];
  static double w[1 << 20];
  const double *arg[8];
  double *res[8];
  double dt = DT, sink = 0.0;
  for (int i = 0; i < 1025; ++i) ys[i] = 0.5 * ((i * 37) % 101) / 101.0 - 0.25;
  for (int i = 0; i < NZ; ++i) z[i] = 0.1 * (i + 1);
  for (int r = 0; r < repeat; ++r) {
    double t0 = now();
    for (long k = 0; k < calls; ++k) {
      arg[0] = z; arg[1] = &ys[k & 1023]; arg[2] = &ys[(k & 1023) + 1]; arg[3] = &dt;
      res[0] = z1;
      kkl_step(arg, res, iw, w, 0);
      arg[0] = z1; res[0] = xh;
      kkl_tau(arg, res, iw, w, 0);
      memcpy(z, z1, sizeof z);
      sink += xh[0];
    }
    double t1 = now();
    for (int i = 0; i < NX; ++i) x[i] = 0.1 * (i + 1);
    for (int i = 0; i < NX * NX; ++i) S[i] = (i % (NX + 1) == 0) ? 1.0 : 0.0;
    double t2 = now();
    for (long k = 0; k < calls; ++k) {
      arg[0] = x; arg[1] = S; arg[2] = &ys[k & 1023]; arg[3] = &dt;
      res[0] = xf; res[1] = Sf; res[2] = x1; res[3] = S1;
      ekf_step(arg, res, iw, w, 0);
      memcpy(x, x1, sizeof x);
      memcpy(S, S1, sizeof S);
      sink += xf[0];
    }
    double t3 = now();
    for (int i = 0; i < NX; ++i) x[i] = 0.1 * (i + 1);
    for (int i = 0; i < NX * NX; ++i) S[i] = (i % (NX + 1) == 0) ? 1.0 : 0.0;
    double t4 = now();
    for (long k = 0; k < calls; ++k) {
      arg[0] = x; arg[1] = S; arg[2] = &ys[k & 1023]; arg[3] = &ys[(k & 1023) + 1];
      arg[4] = &dt;
      res[0] = x1; res[1] = S1;
      ekf_ct_step(arg, res, iw, w, 0);
      memcpy(x, x1, sizeof x);
      memcpy(S, S1, sizeof S);
      sink += x[0];
    }
    double t5 = now();
    printf("%.6e %.6e %.6e\n", (t1 - t0) / calls, (t3 - t2) / calls, (t5 - t4) / calls);
  }
  fprintf(stderr, "%g\n", sink);
  return 0;
}
"""


def n_ops(f: ca.Function) -> tuple[int, int]:
    """(arithmetic instructions, of which transcendental) of an SX function."""
    ids = [f.instruction_id(k) for k in range(f.n_instructions())]
    ops = [i for i in ids if i not in _NOT_OPS]
    return len(ops), sum(1 for i in ops if i in _TRANSCENDENTAL)


def make_observer(preset: str, system) -> KKLObserver:
    cfg = resolve_stage2_options(preset, {"dtype": "float64"})
    model = build_model(system.nx, system.ny, system.domain, cfg, "noderen", generator(0))
    return KKLObserver(model.eval(), f"kkl_opt_latent[{preset}]")


def time_c(fns: dict, ekf: ca.Function, ekf_ct: ca.Function, nx: int, nz: int, calls: int,
           repeat: int, work: Path) -> tuple[float, float, float, Path]:
    cg = ca.CodeGenerator("bench_fns.c", {"with_header": True})
    for f in (fns["step"], fns["tau"], ekf, ekf_ct):
        cg.add(f)
    cg.generate(str(work) + "/")
    for f in (fns["step"], fns["tau"], ekf, ekf_ct):
        if f.sz_iw() > 1 << 16 or f.sz_w() > 1 << 20:
            raise SystemExit(f"{f.name()} needs more work space than the bench main has")
    (work / "bench_main.c").write_text(f"#define NX {nx}\n#define NZ {nz}\n#define DT {DT!r}\n"
                                       + _BENCH_C)
    cc = find_c_compiler()
    subprocess.run(cc + ["-O2", "-o", "bench", "bench_main.c", "bench_fns.c", "-lm"],
                   cwd=work, check=True)
    subprocess.run(cc + ["-O2", "-shared", "-fPIC", "-o", "bench_fns.so", "bench_fns.c", "-lm"],
                   cwd=work, check=True)
    out = subprocess.run([str(work / "bench"), str(calls * 10), str(repeat)], cwd=work,
                         check=True, capture_output=True, text=True).stdout
    t = np.array([[float(v) for v in ln.split()] for ln in out.splitlines()])
    return (float(np.median(t[:, 0])), float(np.median(t[:, 1])), float(np.median(t[:, 2])),
            work / "bench_fns.so")


def bench(obs: KKLObserver, system, calls: int, repeat: int) -> None:
    if obs.ny != 1:
        raise SystemExit("the C loop feeds one measurement per step: a system with ny = 1")
    fns = to_casadi(obs)
    ekf = ekf_step_function(system, 1.0, 1.0)
    ekf_ct = ekf_ct_step_function(system, 1.0, 1.0)
    nx, nz = obs.nx, obs.nz
    z0 = np.asarray(fns["T"](0.5 * (system.domain[0] + system.domain[1]))).ravel()
    y_prev, y = np.array([0.2]), np.array([0.3])
    z_dm, yp_dm, y_dm = ca.DM(z0), ca.DM(y_prev), ca.DM(y)
    with tempfile.TemporaryDirectory(prefix="bench_deploy_") as tmp:
        c_obs, c_ekf, c_ekf_ct, so = time_c(fns, ekf, ekf_ct, nx, nz, calls, repeat, Path(tmp))
        ext_step, ext_tau = ca.external("kkl_step", str(so)), ca.external("kkl_tau", str(so))
        t_ext = median_per_call(lambda: ext_tau(ext_step(z_dm, yp_dm, y_dm, DT)), calls, repeat)
    t_sx = median_per_call(lambda: fns["tau"](fns["step"](z_dm, yp_dm, y_dm, DT)), calls,
                           repeat)
    x_dm, S_dm = ca.DM([0.1, 0.2]), ca.DM.eye(nx)
    t_ekf_sx = median_per_call(lambda: ekf(x_dm, S_dm, y_dm, DT), calls, repeat)
    t_ekf_ct_sx = median_per_call(lambda: ekf_ct(x_dm, S_dm, yp_dm, y_dm, DT), calls, repeat)
    model = obs.model
    with torch.no_grad():
        mats = model.phi.matrices()
    zt = torch.as_tensor(z0, dtype=obs.dtype)[None]   # torch runs in the model's own dtype
    ypt = torch.as_tensor(y_prev, dtype=obs.dtype)[None]
    yt = torch.as_tensor(y, dtype=obs.dtype)[None]

    def torch_update():
        with torch.no_grad():
            z1 = rk4_step(lambda a, b: model.phi.apply(mats, a, b), zt, ypt, DT, u_next=yt)
            return model.tau(z1)

    t_torch = median_per_call(torch_update, max(calls // 10, 10), repeat)
    ops_step, tr_step = n_ops(fns["step"])
    ops_tau, tr_tau = n_ops(fns["tau"])
    ops_ekf, tr_ekf = n_ops(ekf)
    ops_ekf_ct, tr_ekf_ct = n_ops(ekf_ct)
    try:
        import l4casadi  # noqa: F401
        l4 = "importable, not timed by this script"
    except ImportError as exc:
        l4 = f"not timed: cannot import l4casadi ({exc})"
    origin = "trained checkpoint" if obs.meta.get("architecture") else "untrained"
    print(f"\n{obs.name}: nx={nx}, nz={nz}, nq={getattr(model.phi, 'nq', '-')}, "
          f"hidden={model.T.hidden} x {model.T.layers} ({origin}); "
          f"torch in {str(obs.dtype).replace('torch.', '')}, C and CasADi in float64")
    print(f"FLOPs per update: observer step {ops_step} ({tr_step} tanh/exp) + tau {ops_tau} "
          f"({tr_tau}) = {ops_step + ops_tau};  EKF step {ops_ekf} ({tr_ekf} transcendental), "
          f"continuous-time EKF step {ops_ekf_ct} ({tr_ekf_ct})")
    rows = [("C (CasADi codegen, cc -O2, C loop)", c_obs),
            ("casadi.external (same .so, from Python)", t_ext),
            ("CasADi SX Function (from Python)", t_sx),
            (f"torch (rk4_step + tau, no_grad, {torch.get_num_threads()} thread"
             f"{'s' if torch.get_num_threads() > 1 else ''})", t_torch)]
    print(f"{'observer update, batch 1':<44} {'time/call':>12} {'/ C obs':>9} {'torch /':>9}")
    for name, t in rows:
        print(f"{name:<44} {t * 1e6:10.3f} us {t / c_obs:9.1f} {t_torch / t:9.1f}")
    for name, t in (("EKF step in C (CasADi codegen, cc -O2)", c_ekf),
                    ("EKF step, CasADi SX Function (from Python)", t_ekf_sx),
                    ("ekf_ct step in C (CasADi codegen, cc -O2)", c_ekf_ct),
                    ("ekf_ct step, CasADi SX (from Python)", t_ekf_ct_sx)):
        print(f"{name:<44} {t * 1e6:10.3f} us {t / c_obs:9.1f} {t_torch / t:9.1f}")
    print(f"l4casadi: {l4}")
    print(f"target C >= 50x faster than torch: {t_torch / c_obs:.0f}x "
          f"({'met' if t_torch / c_obs >= 50 else 'NOT met'})")


def main(argv=None) -> None:
    p = arguments(__doc__, threads=1)
    p.add_argument("--preset", nargs="*", default=["quick"], choices=sorted(STAGE2_PRESETS),
                   help="stage-2 architectures to build (untrained)")
    add_run_argument(p, help="a run folder: time its trained observer instead")
    p.add_argument("--variant", default="kkl_opt_latent", help="with --run: which observer")
    p.add_argument("--calls", type=int, default=2000)
    p.add_argument("--repeat", type=int, default=7)
    args = p.parse_args(argv)
    pin_threads(args.threads)
    system = get_system("vdp")
    if args.run is not None:
        obs = load_observer(observer_path(args.run / "stage2", canonical_variant(args.variant)))
        bench(obs, get_system(obs.meta["system"]), args.calls, args.repeat)
        return
    for preset in args.preset:
        bench(make_observer(preset, system), system, args.calls, args.repeat)


if __name__ == "__main__":
    main()
