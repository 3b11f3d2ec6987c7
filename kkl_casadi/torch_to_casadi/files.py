"""The files of an exported observer: serialized CasADi functions, C sources, a C main.

:func:`kkl_casadi.job.export_run` (``kkl-casadi export RUN_DIR``) writes them with the
functions here.  Layout of the output folder::

    T.casadi, step.casadi, tau.casadi, phi.casadi   casadi.Function.save (plain casadi loads them)
    info_inv.casadi                                the run's stage-1 P̂⁻¹ (when the run has one)
    observer.json                                  nx, ny, nz, dt, fingerprint, Q, R, variant, ...
    kkl_observer.c, kkl_observer.h                 with c=True: CasADi's CodeGenerator
    main.c, main                                   with c=True: t, y [, u] per line from stdin
                                                   -> x̂ per line on stdout

Every file is written atomically (:func:`kkl_casadi.storage.atomic_write_bytes`).
"""

from __future__ import annotations

import logging
import os
import shlex
import shutil
import string
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from ..storage import atomic_write_bytes, atomic_write_text
from .errors import CompilerNotFoundError, DeployError

log = logging.getLogger(__name__)

__all__ = ["BUILD_CMD", "C_BASENAME", "FORMAT", "FUNCTION_PREFIX", "build_c", "check_writable",
           "find_c_compiler", "save_function", "signature", "write_c_sources"]

#: observer.json["format"].  2 (0.2.0): ``step(z, y_prev, y, [u,] dt)``, y linear over the step,
#: and main.c reads ``t y [u]`` per line and prints one estimate per sample (protocol version
#: 2); 1 (0.1): ``step(z, y, [u,] dt)`` with y held, main.c reading y alone at the run's dt and
#: printing one line more than it read.
FORMAT = "kkl-casadi-deploy/2"
C_BASENAME = "kkl_observer"
FUNCTION_PREFIX = "kkl"
#: The command that builds the example (run in the output folder).
BUILD_CMD = ["-O2", "-o", "main", "main.c", f"{C_BASENAME}.c", "-lm"]

_MAIN_C = string.Template(r"""/* Run the exported KKL observer ($variant, system $system)
 * on measurements read from stdin.
 *
 * Written by kkl-casadi export.  Build and run in this folder:
 *
 *     cc -O2 -o main main.c $c_file -lm
 *     ./main [XHAT0_1 ... XHAT0_$nx] < recording.csv
 *
 * stdin holds one sample per line: its time t_k (s), the measurement y_k ($ny number(s))$input_doc,
 * separated by blanks or commas; a header line before the first sample, empty lines and
 * lines starting with '#' are skipped.  The times must increase; the steps may vary (the
 * observer steps by t_k - t_{k-1}, no sample period is compiled in).  It prints one line per
 * sample, the estimate at t_k from y_0 ... y_k ($nx numbers, %.17g): for the first sample
 * xhat_0 = tau(z_0), z_0 = T(xhat0) (default xhat0: the centre of the training domain); for
 * each later one the observer step z_k = $step_doc over [t_{k-1}, t_k], y linear between the two
 * samples, then xhat_k = tau(z_k).$input_check_doc
 *
 * Exit status: 0 at the end of stdin; 1 for a line it refuses (wrong count of numbers, a
 * number that is not finite, a time that does not increase$input_exit_doc), with one line on
 * stderr; 2 for wrong arguments.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "$h_file"

#define NX $nx
#define NY $ny
#define NU $nu
#define NZ $nz
#define NCOL (1 + NY + NU) /* t, y, u */
#define LINE_MAX_CHARS 65536

static const casadi_real XHAT0[NX] = {$xhat0};
/* input_domain, the box U the observer was trained on (u outside it is refused) */
static const casadi_real U_LO[NU > 0 ? NU : 1] = {$u_lo};
static const casadi_real U_HI[NU > 0 ? NU : 1] = {$u_hi};
static const casadi_real U_TOL = $u_tol;

typedef int (*eval_t)(const casadi_real **, casadi_real **, casadi_int *, casadi_real *, int);
typedef int (*work_t)(casadi_int *, casadi_int *, casadi_int *, casadi_int *);

static const casadi_real **arg;
static casadi_real **res;
static casadi_int *iw;
static casadi_real *w;

/* One work space large enough for T, step and tau. */
static int setup(void) {
  work_t works[3] = {${prefix}_T_work, ${prefix}_step_work, ${prefix}_tau_work};
  casadi_int n_arg = 5, n_res = 1, n_iw = 1, n_w = 1;
  for (int i = 0; i < 3; ++i) {
    casadi_int a, r, ii, ww;
    if (works[i](&a, &r, &ii, &ww)) return 1;
    if (a > n_arg) n_arg = a;
    if (r > n_res) n_res = r;
    if (ii > n_iw) n_iw = ii;
    if (ww > n_w) n_w = ww;
  }
  arg = malloc(sizeof(*arg) * (size_t)n_arg);
  res = malloc(sizeof(*res) * (size_t)n_res);
  iw = malloc(sizeof(*iw) * (size_t)n_iw);
  w = malloc(sizeof(*w) * (size_t)n_w);
  return !(arg && res && iw && w);
}

static int call(eval_t f, const casadi_real *a0, const casadi_real *a1, const casadi_real *a2,
                const casadi_real *a3, const casadi_real *a4, casadi_real *out) {
  arg[0] = a0;
  arg[1] = a1;
  arg[2] = a2;
  arg[3] = a3;
  arg[4] = a4;
  res[0] = out;
  return f(arg, res, iw, w, 0);
}

static void print_vec(const casadi_real *v, int n) {
  for (int i = 0; i < n; ++i) printf(i ? " %.17g" : "%.17g", (double)v[i]);
  putchar('\n');
}

/* 0 if t and y are finite and u lies in input_domain; else the message on stderr and 1. */
static int check_sample(long k, const casadi_real *row) {
  const casadi_real *y = row + 1;
  if (!isfinite((double)row[0])) {
    fprintf(stderr, "line %ld: t = %g is not finite; give the sample's time\n", k,
            (double)row[0]);
    return 1;
  }
  for (int j = 0; j < NY; ++j) {
    if (!isfinite((double)y[j])) {
      fprintf(stderr, "line %ld: y_%d = %g is not finite; give finite measurements\n", k,
              j + 1, (double)y[j]);
      return 1;
    }
  }
  for (int j = 0; j < NU; ++j) {
    double v = (double)y[NY + j];
    if (!isfinite(v)) {
      fprintf(stderr, "line %ld: u_%d = %g is not finite; give finite inputs\n", k, j + 1, v);
      return 1;
    }
    if (!(v >= U_LO[j] - U_TOL && v <= U_HI[j] + U_TOL)) {
      fprintf(stderr, "line %ld: u_%d = %.17g leaves input_domain [%.17g, %.17g] (the box U "
              "the observer was trained on); scale the input into U, or retrain with a wider "
              "input_domain\n", k, j + 1, v, (double)U_LO[j], (double)U_HI[j]);
      return 1;
    }
  }
  return 0;
}

/* Parse exactly NCOL numbers from a line; 1 = parsed, 0 = skip the line, -1 = malformed. */
static int parse_line(char *line, casadi_real *y) {
  char *p = line;
  while (*p == ' ' || *p == '\t' || *p == '\r' || *p == '\n') ++p;
  if (*p == '\0' || *p == '#') return 0;
  for (int i = 0; i < NCOL; ++i) {
    while (*p == ' ' || *p == '\t' || *p == ',') ++p;
    char *end;
    y[i] = strtod(p, &end);
    if (end == p) return -1;
    p = end;
  }
  while (*p == ' ' || *p == '\t' || *p == ',' || *p == '\r' || *p == '\n') ++p;
  return *p == '\0' ? 1 : -1;
}

/* A line whose first field is not a number (a header of column names) is not a sample. */
static int is_header(const char *line) {
  const char *p = line;
  while (*p == ' ' || *p == '\t') ++p;
  char *end;
  strtod(p, &end);
  return end == p;
}

int main(int argc, char **argv) {
  casadi_real xhat0[NX], z[NZ], z_next[NZ], xhat[NX], row[NCOL], prev[NCOL], h;
  casadi_real *y = row + 1, *py = prev + 1;
  static char line[LINE_MAX_CHARS];
  if (argc != 1 && argc != NX + 1) {
    fprintf(stderr, "usage: %s [XHAT0_1 ... XHAT0_%d] < recording.csv\n", argv[0], NX);
    return 2;
  }
  for (int i = 0; i < NX; ++i) {
    if (argc == 1) {
      xhat0[i] = XHAT0[i];
    } else {
      char *end;
      xhat0[i] = strtod(argv[i + 1], &end);
      if (end == argv[i + 1] || *end != '\0') {
        fprintf(stderr, "xhat0 entry %d is not a number: %s\n", i + 1, argv[i + 1]);
        return 2;
      }
    }
  }
  if (setup()) {
    fprintf(stderr, "cannot allocate the work space\n");
    return 1;
  }
  if (call(${prefix}_T, xhat0, 0, 0, 0, 0, z)) return 1;
  long k = 0, n = 0;
  int header_allowed = 1;
  while (fgets(line, sizeof line, stdin)) {
    ++k;
    int got = parse_line(line, row);
    if (got == 0) continue;
    if (got < 0 && header_allowed && is_header(line)) {
      header_allowed = 0;
      continue;
    }
    header_allowed = 0;
    if (got < 0) {
      fprintf(stderr, "line %ld: expected %d numbers (t, then %d for y%s)\n", k, NCOL, NY,
              NU ? " and u" : "");
      return 1;
    }
    if (check_sample(k, row)) return 1;
    if (n++ > 0) { /* the step over [t_{k-1}, t_k], now that y_k has arrived */
      h = row[0] - prev[0];
      if (!(h > 0)) {
        fprintf(stderr, "line %ld: t = %.17g does not increase (the sample before: %.17g); "
                "sort the samples and drop repeated times\n", k, (double)row[0],
                (double)prev[0]);
        return 1;
      }
      if ($step_call) return 1;
      memcpy(z, z_next, sizeof z);
    }
    if (call(${prefix}_tau, z, 0, 0, 0, 0, xhat)) return 1;
    print_vec(xhat, NX);
    memcpy(prev, row, sizeof prev);
  }
  return 0;
}
""")


def check_writable(out: Path) -> None:
    """Make the folder ``out`` (refused if it is a file or cannot be written)."""
    if out.exists() and not out.is_dir():
        raise DeployError(f"--out {out} exists and is not a directory; give a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".kkl_write_test"):
            pass
    except OSError as exc:
        raise DeployError(f"cannot write to --out {out} ({exc.strerror or exc}); give a "
                          "writable directory") from None


def save_function(f: ca.Function, path: Path) -> Path:
    """``f.save`` into a scratch folder, then an atomic copy to ``path``."""
    with tempfile.TemporaryDirectory(prefix="kkl_save_") as tmp:
        scratch = Path(tmp) / path.name
        f.save(str(scratch))
        data = scratch.read_bytes()
    return atomic_write_bytes(path, data)


def signature(f: ca.Function) -> dict:
    """The names and shapes of ``f``'s inputs and outputs, as observer.json lists them."""
    return {"name": f.name(),
            "inputs": {f.name_in(i): list(f.size_in(i)) for i in range(f.n_in())},
            "outputs": {f.name_out(i): list(f.size_out(i)) for i in range(f.n_out())}}


def write_c_sources(out: Path, fns: dict[str, ca.Function], meta: dict) -> list[str]:
    """CasADi C code of ``T``, ``step``, ``tau``, ``phi`` (+ header) and the example main.c.

    ``meta`` is observer.json's content; with known inputs (``nu``) its ``input_domain`` is
    baked into main.c, which refuses a line whose u leaves it (as the torch observer does).
    """
    cg = ca.CodeGenerator(f"{C_BASENAME}.c", {"with_header": True})
    for key in ("T", "step", "tau", "phi"):
        cg.add(fns[key])
    names = [f"{C_BASENAME}.c", f"{C_BASENAME}.h"]
    with tempfile.TemporaryDirectory(prefix="kkl_cg_") as tmp:
        cg.generate(tmp + os.sep)
        for fname in names:
            atomic_write_bytes(out / fname, (Path(tmp) / fname).read_bytes())
    nu = int(meta.get("nu", 0))
    p = FUNCTION_PREFIX
    if nu:
        if "input_domain" not in meta:
            raise DeployError("a system with inputs needs meta['input_domain'] (the box U) "
                              "for the C main; export it with kkl_casadi.job.export_run")
        u_lo, u_hi = ([float(v) for v in b] for b in meta["input_domain"])
    else:
        u_lo = u_hi = [0.0]
    # the tolerance of kkl_casadi.evaluation.inputs.check_input
    u_tol = 1e-9 * max([1.0] + [abs(v) for v in u_lo + u_hi])
    main = _MAIN_C.substitute(
        variant=meta["variant"], system=meta["system"], nx=meta["nx"], ny=meta["ny"], nu=nu,
        nz=meta["nz"], prefix=p,
        input_doc=f" then the known input u_k ({nu} number(s))" if nu else "",
        step_doc=("step(z_{k-1}, y_{k-1}, y_k, u_{k-1}, t_k - t_{k-1}) (u held over the step)"
                  if nu else "step(z_{k-1}, y_{k-1}, y_k, t_k - t_{k-1})"),
        step_call=(f"call({p}_step, z, py, y, py + NY, &h, z_next)" if nu
                   else f"call({p}_step, z, py, y, &h, 0, z_next)"),
        xhat0=", ".join(repr(float(v)) for v in meta["xhat0_default"]),
        u_lo=", ".join(map(repr, u_lo)), u_hi=", ".join(map(repr, u_hi)), u_tol=repr(u_tol),
        input_check_doc=("\n * A line whose u leaves input_domain (the box U the observer "
                         "was trained on,\n * U_LO..U_HI below) is refused." if nu else ""),
        input_exit_doc=", a u outside input_domain" if nu else "",
        c_file=f"{C_BASENAME}.c", h_file=f"{C_BASENAME}.h")
    atomic_write_text(out / "main.c", main)
    return names + ["main.c"]


def find_c_compiler() -> list[str]:
    """The C compiler command: ``$CC`` if set, else the first of cc, gcc, clang on PATH.

    Raises
    ------
    CompilerNotFoundError
    """
    env = os.environ.get("CC", "").strip()
    if env:
        parts = shlex.split(env)
        exe = shutil.which(parts[0])
        if exe is None:
            raise CompilerNotFoundError(f"CC={env!r} is not an executable on PATH; set CC to "
                                        "a C compiler or unset it")
        return [exe] + parts[1:]
    for cand in ("cc", "gcc", "clang"):
        exe = shutil.which(cand)
        if exe is not None:
            return [exe]
    raise CompilerNotFoundError("no C compiler found (CC is unset and none of cc, gcc, clang "
                                "is on PATH); install one (e.g. apt-get install gcc) or set CC")


def build_c(out, *, timeout: float = 300.0) -> Path:
    """Compile ``main.c`` + the generated sources in ``out`` into ``out/main`` (atomically).

    Raises
    ------
    CompilerNotFoundError
        No compiler (:func:`find_c_compiler`).
    DeployError
        The sources are missing or the compiler failed (its message is included).
    """
    out = Path(out)
    for fname in ("main.c", f"{C_BASENAME}.c", f"{C_BASENAME}.h"):
        if not (out / fname).is_file():
            raise DeployError(f"{out / fname} is missing; export with c=True (--c) first")
    cc = find_c_compiler()
    fd, tmp = tempfile.mkstemp(prefix=".main.", suffix=".tmp", dir=out)
    os.close(fd)
    cmd = cc + ["-O2", "-o", tmp, "main.c", f"{C_BASENAME}.c", "-lm"]
    try:
        proc = subprocess.run(cmd, cwd=out, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
            raise DeployError(f"the C compiler failed ({' '.join(cmd)}): " + " | ".join(tail))
        os.chmod(tmp, 0o755)
        os.replace(tmp, out / "main")
    except subprocess.TimeoutExpired:
        raise DeployError(f"the C compiler did not finish within {timeout:g} s") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out / "main"


