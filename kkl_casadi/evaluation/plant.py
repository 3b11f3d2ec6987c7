"""Noisy plant simulation for the standard evaluation protocol (docs/design.md).

The plant is the paper's eq:sys,

.. math::

    \\dot x = f(x) + w, \\qquad y = h(x) + v,

sampled on the grid ``t_k = k dt``, ``k = 0 .. K``.  The drift is integrated with classical RK4
(:func:`kkl_casadi.integrate.rk4_step`) on a grid :data:`PLANT_SUBSTEPS` times finer than the
samples, so that no estimator shares the plant's integrator; the process noise
``w_k ~ N(0, sigma_w^2 I)`` is one draw per sample, held constant over ``t_k -> t_{k+1}`` and
added to the drift; the measurements are ``y_k = h(x(t_k)) + v_k`` at every sample
``k = 0 .. K`` with ``v_k ~ N(0, sigma_v^2 I)`` i.i.d.  Everything is batched over
trajectories.  The noise is drawn from a seeded CPU :class:`torch.Generator` in float64
and only then moved to the target device/dtype, so a seed gives the same noise on CPU and GPU and
bit-identical trajectories on CPU.

Two engines integrate the same RK4 steps.  For a :class:`~kkl_casadi.SymbolicSystem` in float64
on the CPU, one sample interval (its ``substeps`` RK4 steps, built from the system's own CasADi
expressions) is compiled to machine code by CasADi's JIT with the system's C compiler (once
per system and step, well under a second), then mapped over the batch (``Function.map``: one
call per sample for every trajectory).  Otherwise (another dtype or device, a torch model, an
empty batch, or no working C compiler) the exported torch modules step in a Python loop, which
pays a few microseconds of overhead per operation and step.  Both agree to float64 rounding
(``tests/test_evaluation_plant.py``); ``benchmarks/bench_plant.py`` prints their times side by
side.

Three scenarios are predefined: :data:`TEST_M` (measurement noise, sigma_v = 0.5),
:data:`TEST_W` (process noise, sigma_w = 0.25) and :data:`TEST_N` (neither: the observer's
own bias).  Trajectories that leave the system's domain are *flagged*
(:attr:`PlantTrajectory.left_domain`), never dropped here (an evaluation leaves out only
those whose state becomes non-finite, :func:`~kkl_casadi.evaluation.metrics.evaluate_observers`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import tempfile
import zlib
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
import torch

from ..errors import ConfigError, DataError, SystemDefinitionError
from ..integrate import rk4_step
from ..seeding import check_seed
from ..seeding import generator as _seeded
from ..observer import torch_model
from .inputs import check_input

Tensor = torch.Tensor
log = logging.getLogger(__name__)

#: RK4 steps of the plant per sample interval: the plant is integrated more finely than any
#: estimator's own step (no estimator shares the plant's integrator, docs/design.md).
PLANT_SUBSTEPS = 10

__all__ = [
    "PLANT_SUBSTEPS",
    "TESTS",
    "TEST_M",
    "TEST_N",
    "TEST_W",
    "NoiseSpec",
    "PlantTrajectory",
    "TestSpec",
    "draw_initial_states",
    "get_test",
    "initial_state_seed",
    "accumulate_compiled",
    "input_seed",
    "jit_failure",
    "jit_function",
    "n_steps_for",
    "noise_seed",
    "simulate_plant",
    "validation_seed",
    "time_grid",
]


@dataclasses.dataclass(frozen=True)
class NoiseSpec:
    """A noise scenario of the evaluation protocol.

    Parameters
    ----------
    name : str
        Short name used as key in ``metrics.json`` (``"M"``, ``"W"``...).
    sigma_v : float
        Standard deviation of the measurement noise ``v_k ~ N(0, sigma_v^2 I)`` (eq:sys_y).
    sigma_w : float
        Standard deviation of the process noise ``w_k ~ N(0, sigma_w^2 I)``, held over each
        step and added to the drift (eq:sys_x).
    description : str
        Human-readable description (goes into the ``protocol`` block).
    """

    __test__ = False  # not a pytest test class, despite the TestSpec alias

    name: str
    sigma_v: float = 0.0
    sigma_w: float = 0.0
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(f"NoiseSpec.name must be a non-empty string, got {self.name!r}")
        for key in ("sigma_v", "sigma_w"):
            val = getattr(self, key)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not (
                    math.isfinite(val) and val >= 0):
                raise ConfigError(
                    f"NoiseSpec.{key} must be a finite number >= 0, got {val!r}")

    def to_dict(self) -> dict:
        """JSON-able description ``{"name", "sigma_v", "sigma_w", "description"}``."""
        return dataclasses.asdict(self)


#: Alias: a test of the protocol *is* its noise specification.
TestSpec = NoiseSpec

#: Test M of docs/design.md: measurement noise only, v_k ~ N(0, 0.5^2), w = 0.
TEST_M = NoiseSpec("M", sigma_v=0.5, sigma_w=0.0,
                   description="measurement noise: w = 0, v_k ~ N(0, 0.5^2) i.i.d.")
#: Test W of docs/design.md: process noise only, w_k ~ N(0, 0.25^2 I) held per step, v = 0.
TEST_W = NoiseSpec("W", sigma_v=0.0, sigma_w=0.25,
                   description="process noise: v = 0, w_k ~ N(0, 0.25^2 I) held over each step")
#: Test N: Test M without its noise (w = 0, v = 0), on the same initial states: what is left
#: is the observer's own error (bias of the learned maps, slow convergence).
TEST_N = NoiseSpec("N", sigma_v=0.0, sigma_w=0.0,
                   description="noise-free: w = 0, v = 0 (Test M without its noise)")
#: The predefined tests by name.
TESTS = {"M": TEST_M, "W": TEST_W, "N": TEST_N}


def get_test(test: NoiseSpec | str) -> NoiseSpec:
    """Return the :class:`NoiseSpec` for ``test`` (a spec, or the name ``"M"`` / ``"W"``)."""
    if isinstance(test, NoiseSpec):
        return test
    if isinstance(test, str) and test.upper() in TESTS:
        return TESTS[test.upper()]
    raise ConfigError(f"unknown test {test!r}: use 'M', 'W', 'N' or a NoiseSpec(...)")


def _box(system: Any, attr: str) -> tuple[np.ndarray, np.ndarray]:
    box = getattr(system, attr, None)
    if box is None and attr == "init_box":
        lo, hi = _box(system, "domain")
        c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
        return c - 0.8 * r, c + 0.8 * r
    if box is None:
        raise SystemDefinitionError(f"system {getattr(system, 'name', system)!r} has no {attr}")
    lo = np.asarray(box[0], dtype=np.float64).reshape(-1)
    hi = np.asarray(box[1], dtype=np.float64).reshape(-1)
    if lo.shape != hi.shape or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) \
            or not np.all(hi > lo):
        raise SystemDefinitionError(f"{attr} {box!r} is not a finite box with lower < upper")
    return lo, hi


def _derived_seed(seed: int, stream: bytes) -> int:
    ss = np.random.SeedSequence([check_seed(seed), zlib.crc32(stream)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def input_seed(seed: int) -> int:
    """Seed of the input signal of an evaluation, derived from the run seed (independent of
    every test's noise stream)."""
    return _derived_seed(seed, b"known input u")


def initial_state_seed(seed: int) -> int:
    """Seed of the initial states ``(x0, x̂0)`` of an evaluation, derived from the protocol
    seed with its own label (the trainings of a run draw from ``generator(seed)`` and streams
    of their own: no training sample is a test's initial state)."""
    return _derived_seed(seed, b"initial states")


def validation_seed(seed: int, purpose: str | None = None) -> int:
    """Seed of the validation trajectories of a run (initial states and noise), derived from
    the run seed with its own label: the choices made on them never see the test's.  With a
    ``purpose`` (e.g. ``"kkl_regress rates"``), the seed of validation trajectories of their
    own for a choice made inside one training, apart from those the run chooses its variant
    on."""
    label = b"validation trajectories"
    if purpose is not None:
        label += b": " + str(purpose).encode()
    return _derived_seed(seed, label)


def noise_seed(seed: int, test: NoiseSpec | str) -> int:
    """Seed of the noise stream of ``test`` derived from the run seed (stable across runs)."""
    return _derived_seed(seed, get_test(test).name.encode())


def draw_initial_states(system: Any, n: int, seed: int, *, dtype: torch.dtype = torch.float64,
                        device: str | torch.device | None = None) -> tuple[Tensor, Tensor]:
    """Draw true initial states and observer guesses, independent and uniform in the init box.

    ``x0, xhat0 ~ U(init_box)`` independently (protocol of docs/design.md; the init box is
    ``system.init_box``, or the domain shrunk by 0.8 about its centre when the system has none).

    Parameters
    ----------
    system : SymbolicSystem
    n : int
        Number of trajectories.
    seed : int
        The protocol seed; the draw comes from a stream derived from it with its own label
        (:func:`initial_state_seed`), so it shares no numbers with the training draws of a run
        of the same seed; same seed -> same numbers.
    dtype, device : torch dtype and device of the result (drawn in float64 on CPU first).

    Returns
    -------
    x0, xhat0 : Tensor ``(n, nx)``
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ConfigError(f"n (number of trajectories) must be a positive integer, got {n!r}")
    lo, hi = _box(system, "init_box")
    gen = _seeded(initial_state_seed(seed))
    lo_t, hi_t = torch.from_numpy(lo), torch.from_numpy(hi)
    u = torch.rand((2, int(n), lo.size), generator=gen, dtype=torch.float64)
    pts = lo_t + (hi_t - lo_t) * u
    pts = pts.to(dtype=dtype, device=device)
    return pts[0], pts[1]


def n_steps_for(dt: float, horizon: float) -> int:
    """Number of steps K with ``K dt = horizon`` (``horizon`` must be a multiple of ``dt``)."""
    for key, val in (("dt", dt), ("horizon", horizon)):
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not (
                math.isfinite(val) and val > 0):
            raise ConfigError(f"{key} must be a positive finite number, got {val!r}")
    k = round(horizon / dt)
    if k < 1 or abs(k * dt - horizon) > 1e-9 * max(1.0, horizon):
        raise ConfigError(f"horizon={horizon} is not a whole number of steps dt={dt}")
    return int(k)


def time_grid(n_steps: int, dt: float, *, dtype=torch.float64, device=None) -> Tensor:
    """``t_k = k dt`` for ``k = 0 .. n_steps`` (computed as products, no accumulated drift)."""
    return torch.arange(n_steps + 1, dtype=torch.float64).mul(dt).to(dtype=dtype, device=device)


@dataclasses.dataclass
class PlantTrajectory:
    """A batch of simulated plant trajectories.

    Attributes
    ----------
    t : Tensor ``(K+1,)``, the times ``t_k = k dt``.
    x : Tensor ``(B, K+1, nx)``, the true states ``x(t_0) ... x(t_K)``.
    y : Tensor ``(B, K+1, ny)``, the measurements ``y_0 ... y_K`` (the observers' input; the
        estimate at t_k uses ``y_0 ... y_k``).
    y_clean : Tensor ``(B, K+1, ny)``, ``h(x(t_k))`` without noise.
    w : Tensor ``(B, K, nx)``, the process noise held over each step.
    v : Tensor ``(B, K+1, ny)``, the measurement noise.
    left_domain : Tensor ``(B,)`` bool, True where ``x`` left ``system.domain`` (or became
        non-finite) at some ``t_k``.
    exit_time : Tensor ``(B,)``, first time outside the domain (``inf`` if never).
    test : NoiseSpec, dt : float, seed : int or None.
    u : Tensor ``(B, K+1, nu)`` or None, the known input at each sample, held over the step
        that follows it (systems with inputs only; every observer is driven by the same one).
    """

    t: Tensor
    x: Tensor
    y: Tensor
    y_clean: Tensor
    w: Tensor
    v: Tensor
    left_domain: Tensor
    exit_time: Tensor
    test: NoiseSpec
    dt: float
    seed: int | None = None
    u: Tensor | None = None

    @property
    def n_traj(self) -> int:
        return self.x.shape[0]

    @property
    def n_steps(self) -> int:
        """K, the number of sample intervals (``y`` has K + 1 samples)."""
        return self.x.shape[1] - 1

    def subset(self, keep: Tensor) -> PlantTrajectory:
        """The trajectories ``keep`` (a boolean ``(B,)`` mask or indices) of this batch."""
        def cut(v):
            return None if v is None else v[keep]
        return dataclasses.replace(self, x=self.x[keep], y=self.y[keep],
                                   y_clean=self.y_clean[keep], w=self.w[keep],
                                   v=self.v[keep], left_domain=self.left_domain[keep],
                                   exit_time=self.exit_time[keep], u=cut(self.u))

    @property
    def finite(self) -> Tensor:
        """``(B,)`` bool: True where the state and the measurements stay finite."""
        return torch.isfinite(self.x).all(dim=(1, 2)) & torch.isfinite(self.y).all(dim=(1, 2))

    def summary(self) -> dict:
        """JSON-able summary: number of trajectories and how many left the domain."""
        return {"n_traj": self.n_traj, "n_steps": self.n_steps, "dt": self.dt,
                "left_domain": int(self.left_domain.sum().item()), "test": self.test.name}


def simulate_plant(system: Any, x0: Tensor, test: NoiseSpec | str = "M", *, dt: float = 0.01,
                   horizon: float = 30.0, n_steps: int | None = None, seed: int = 0,
                   generator: torch.Generator | None = None,
                   model: Any = None, u: Tensor | None = None,
                   substeps: int | None = None, warn_left: bool = True,
                   engine: str = "auto") -> PlantTrajectory:
    """Simulate eq:sys with held process noise and sampled noisy measurements.

    RK4 on ``x' = f(x) + w_k`` over ``[t_k, t_{k+1}]`` in ``substeps`` steps of ``dt /
    substeps`` with ``w_k`` held (zero-order hold), and ``y_k = h(x(t_k)) + v_k`` at every
    sample:

    .. math::

        x_{k+1} = \\mathrm{RK4}^{s}(f(\\cdot) + w_k, x_k, dt / s), \\quad
        w_k \\sim N(0, \\sigma_w^2 I), \\quad y_k = h(x_k) + v_k, \\quad
        v_k \\sim N(0, \\sigma_v^2 I), \\quad k = 0 \\dots K.

    Parameters
    ----------
    system : SymbolicSystem (or a torch model with ``f``, ``h``; then ``domain`` is optional)
    x0 : Tensor ``(B, nx)``; its dtype/device are used throughout.
    test : NoiseSpec or ``"M"`` / ``"W"``
    dt, horizon : float
        Sample time and horizon (``horizon`` a multiple of ``dt``); or give ``n_steps``
        (K, the number of intervals) directly.
    seed : int
        Seed of the noise generator (ignored when ``generator`` is given). Standard normals for
        ``w`` (``(B, K, nx)``) then ``v`` (``(B, K + 1, ny)``) are always drawn in that order,
        so the streams do not depend on the sigmas (common random numbers across tests).
    generator : torch.Generator, optional (CPU)
    model : the torch model to use instead of ``system.to_torch()`` (saves re-exporting).
    u : Tensor ``(B, K + 1, nu)``, the known input of a system with inputs, one sample per
        sample time (required there, refused otherwise;
        :func:`~kkl_casadi.evaluation.inputs.check_input`): the drift is ``f(x, u_k) + w_k``
        over ``[t_k, t_{k+1}]`` and ``y_k = h(x_k, u_k) + v_k``.  ``(B, K, nu)`` is accepted
        too, its last sample then held to t_K.
    substeps : int, default :data:`PLANT_SUBSTEPS`
        RK4 steps per sample interval.
    warn_left : bool
        Log a warning when trajectories leave the domain (the caller who drops them says so
        itself).
    engine : {"auto", "casadi", "torch"}
        Who integrates (module docstring): ``"auto"`` takes the compiled CasADi interval for a
        SymbolicSystem with a float64 CPU ``x0`` (and ``model`` None or the system's own
        ``to_torch()``) when it compiles, else the torch loop; ``"casadi"`` refuses what it
        cannot compile.

    Returns
    -------
    PlantTrajectory
        ``x`` and ``y`` at the K + 1 sample times.
    """
    test = get_test(test)
    if n_steps is None:
        n_steps = n_steps_for(dt, horizon)
    else:
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) \
                or n_steps < 1:
            raise ConfigError(f"n_steps must be a positive integer, got {n_steps!r}")
        n_steps_for(dt, dt)  # validates dt
    n_steps = int(n_steps)
    if not isinstance(x0, torch.Tensor):
        raise DataError(f"x0 must be a torch.Tensor (B, nx), got {type(x0).__name__}")
    nx = getattr(system, "nx", x0.shape[-1] if x0.ndim else None)
    if x0.ndim != 2 or x0.shape[1] != nx:
        raise DataError(f"x0 must have shape (B, nx={nx}), got {tuple(x0.shape)}")
    if not torch.isfinite(x0).all():
        raise DataError("x0 contains NaN or inf")
    if not x0.is_floating_point():
        raise DataError(f"x0 must be a floating-point tensor, got {x0.dtype}")
    substeps = PLANT_SUBSTEPS if substeps is None else substeps
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) \
            or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, got {substeps!r}")
    if engine not in ("auto", "casadi", "torch"):
        raise ConfigError(f"engine must be 'auto', 'casadi' or 'torch', got {engine!r}")
    symbolic = hasattr(system, "f_expr") and hasattr(system, "to_torch")
    if engine == "casadi" and not symbolic:
        raise ConfigError("engine='casadi' needs a SymbolicSystem (its CasADi expressions); "
                          "use engine='torch' for a torch model")
    own_model = symbolic and (model is None or model is system.to_torch())
    if engine == "casadi" and not own_model:
        raise ConfigError("engine='casadi' integrates the system's own expressions, not the "
                          "model= given; leave model out or use engine='torch'")
    interval = None
    if engine == "casadi" or (
            engine == "auto" and own_model and x0.dtype == torch.float64
            and x0.device.type == "cpu" and x0.shape[0] > 0):
        if x0.dtype != torch.float64 or x0.device.type != "cpu":
            raise ConfigError("engine='casadi' integrates float64 arrays on the CPU; pass x0 "
                              "as a float64 CPU tensor or use engine='torch'")
        interval = _compiled_interval(system, dt / int(substeps), int(substeps),
                                      required=engine == "casadi")
    model = model if model is not None else torch_model(system)
    B = x0.shape[0]
    dtype, device = x0.dtype, x0.device
    if u is not None and getattr(system, "nu", 0) and isinstance(u, Tensor) \
            and u.ndim == 3 and u.shape[1] == n_steps:
        u = torch.cat([u, u[:, -1:]], 1)       # the last sample held to t_K
    u = check_input(system, u, B, n_steps + 1, like=x0)
    f, h = _driven(model, u)

    with torch.no_grad():
        ny = h(x0, 0).shape[-1]
        if generator is None:
            generator = _seeded(check_seed(seed))
        else:
            seed = None
        ew = torch.randn((B, n_steps, nx), generator=generator, dtype=torch.float64)
        ev = torch.randn((B, n_steps + 1, ny), generator=generator, dtype=torch.float64)
        w = (test.sigma_w * ew).to(dtype=dtype, device=device)
        v = (test.sigma_v * ev).to(dtype=dtype, device=device)

        def drift(x, kw):
            return f(x, kw[0]) + kw[1]

        h_sub = dt / int(substeps)
        if interval is not None:
            xs = _casadi_states(interval, system, x0, w, u, n_steps)
        else:
            xs = torch.empty((B, n_steps + 1, nx), dtype=dtype, device=device)
            xs[:, 0] = x0
            x = x0
            for k in range(n_steps):
                for _ in range(int(substeps)):
                    x = rk4_step(drift, x, (k, w[:, k]), h_sub)
                xs[:, k + 1] = x
        y_clean = h(xs, None)
        y = y_clean + v
        t = time_grid(n_steps, dt, dtype=dtype, device=device)

        domain = getattr(system, "domain", None)
        ok = torch.isfinite(xs).all(dim=-1)
        if domain is not None:
            lo, hi = _box(system, "domain")
            lo_t = torch.as_tensor(lo, dtype=dtype, device=device)
            hi_t = torch.as_tensor(hi, dtype=dtype, device=device)
            ok = ok & ((xs >= lo_t) & (xs <= hi_t)).all(dim=-1)
        bad = ~ok
        left = bad.any(dim=1)
        first = torch.argmax(bad.to(torch.int8), dim=1)
        exit_time = torch.where(left, t[first], torch.full_like(t[first], math.inf))
    n_left = int(left.sum().item())
    if n_left and warn_left:
        log.warning("%s: plant trajectories that left the domain (still scored): "
                    "Test %s: %d of %d", getattr(system, "name", "system"), test.name,
                    n_left, B)
    return PlantTrajectory(t=t, x=xs, y=y, y_clean=y_clean, w=w, v=v, left_domain=left,
                           exit_time=exit_time, test=test, dt=float(dt), seed=seed, u=u)


#: compiled sample intervals, by (system expressions, step, substeps); None: no compiler
_INTERVALS: dict = {}


def _compiled_interval(system: Any, h_sub: float, substeps: int, *, required: bool):
    """One sample interval of the plant, ``x_{k+1} = RK4^s(f(·, u_k) + w_k, x_k, h)`` (the
    toolkit's :func:`~kkl_casadi.integrate.rk4_step` on SX), JIT-compiled by CasADi with the
    system's C compiler; cached.  None (the torch loop takes over) when it does not compile,
    unless ``required``."""
    key = (system.f.serialize(), float(h_sub), int(substeps))   # full precision constants
    if key in _INTERVALS and (_INTERVALS[key] is not None or not required):
        return _INTERVALS[key]
    xs_ = ca.SX.sym("x", system.nx)
    ws_ = ca.SX.sym("w", system.nx)
    us_ = None if not system.nu else ca.SX.sym("u", system.nu)

    def drift(x, _):
        return (system.f(x) if us_ is None else system.f(x, us_)) + ws_

    x = xs_
    for _ in range(substeps):
        x = rk4_step(drift, x, None, h_sub)
    ins = [xs_, ws_] + ([] if us_ is None else [us_])
    try:
        fn = jit_function("kkl_plant_interval", ins, [x])
    except RuntimeError as exc:
        why = jit_failure(exc)
        if required:
            raise ConfigError(f"engine='casadi' could not compile the plant's step ({why}); "
                              "CasADi's JIT calls gcc: install it, or use engine='torch'") \
                from exc
        log.info("plant simulation: CasADi's JIT could not compile (%s); the torch loop "
                 "integrates instead", why)
        fn = None
    _INTERVALS[key] = fn
    return fn


def jit_function(name: str, ins: list, outs: list) -> ca.Function:
    """``casadi.Function(name, ins, outs)`` JIT-compiled to C by CasADi's ``shell`` compiler
    (gcc, ``-O2``), its temporary files in the temporary folder, never the working directory.

    Raises
    ------
    RuntimeError
        CasADi's, when there is no compiler or the code does not compile
        (:func:`jit_failure` gives its last line)."""
    jit = {"flags": ["-O2"], "directory": tempfile.gettempdir() + os.sep}
    return ca.Function(name, ins, outs, {"jit": True, "compiler": "shell", "jit_options": jit})


def jit_failure(exc: BaseException) -> str:
    """The last non-empty line of a failed JIT compilation's message."""
    return ([ln.strip() for ln in str(exc).splitlines() if ln.strip()] or ["no message"])[-1]


def _casadi_states(interval, system: Any, x0: Tensor, w: Tensor, u: Tensor | None,
                   n_steps: int) -> Tensor:
    """The states ``(B, K + 1, nx)`` of :func:`simulate_plant`: the compiled ``interval``
    accumulated over the samples and mapped over the ``B`` trajectories
    (:func:`accumulate_compiled`), on float64 arrays."""
    B, nx = x0.shape
    if B == 0:
        return torch.empty((0, n_steps + 1, nx), dtype=torch.float64)
    x0_np = x0.detach().numpy()
    steps = [w.detach().numpy()]
    if u is not None:
        steps.append(u[:, :n_steps].detach().numpy())
    xs = np.empty((B, n_steps + 1, nx))
    xs[:, 0] = x0_np
    if n_steps:
        xs[:, 1:] = accumulate_compiled(interval, x0_np, steps)
    return torch.from_numpy(xs)


#: samples per call of :func:`accumulate_compiled`: bounds the memory of the outputs it holds
CHUNK = 512


def accumulate_compiled(step: ca.Function, s0: np.ndarray, steps: Sequence[np.ndarray], *,
                        keep: int = 0, width: int | None = None,
                        cache: dict | None = None) -> np.ndarray:
    """Run ``step(s, *inputs) -> (s_next, ...)`` over K samples of B trajectories.

    ``s0 (B, ns)`` and the per-step inputs ``(B, K, m)``; returns output ``keep`` of every
    step, its first ``width`` entries, ``(B, K, width)`` (output 0 is the state after the
    step), computed by CasADi's ``mapaccum`` over the samples and ``map`` over the
    trajectories in chunks of :data:`CHUNK` samples, so that only the kept part of the
    history is stored.  CasADi's mapped layout, trajectory b's step k in column ``b·K + k``
    of an ``(m, B·K)`` column-major matrix, is the C-ordered ``(B, K, m)`` array itself: the
    arrays are handed over as buffers, without copies.  ``cache`` keeps the mapped functions
    by ``(B, chunk length)``.
    """
    cache = {} if cache is None else cache
    B, K = steps[0].shape[:2]
    sizes = [step.size1_out(i) for i in range(step.n_out())]
    width = sizes[keep] if width is None else width
    out = np.empty((B, K, width))
    s = np.ascontiguousarray(s0, dtype=float)
    for c0 in range(0, K, CHUNK):
        k = min(CHUNK, K - c0)
        fn = cache.get((B, k))
        if fn is None:
            fn = cache[(B, k)] = step.mapaccum(f"{step.name()}_acc", k).map(B)
        buf, run = fn.buffer()
        ins = [s] + [np.ascontiguousarray(a[:, c0:c0 + k], dtype=float) for a in steps]
        res = [np.empty((B, k, n)) for n in sizes]
        for i, arr in enumerate(ins):
            buf.set_arg(i, memoryview(arr))
        for i, arr in enumerate(res):
            buf.set_res(i, memoryview(arr))
        run()
        out[:, c0:c0 + k] = res[keep][:, :, :width]
        s = np.ascontiguousarray(res[0][:, -1])
    return out


def _driven(model: Any, u: Tensor | None):
    """``f(x, k)`` and ``h(x, k)`` of the plant at step k (``k = None``: every step of a
    ``(B, K, nx)`` batch; without inputs ``k`` is ignored)."""
    if u is None:
        return (lambda x, k: model.f(x)), (lambda x, k: model.h(x))

    def pick(k):
        return u if k is None else u[:, k]
    return (lambda x, k: model.f(x, pick(k))), (lambda x, k: model.h(x, pick(k)))


def stack_tests(tests: Sequence[NoiseSpec | str] | NoiseSpec | str) -> list[NoiseSpec]:
    """Normalise one test or a sequence of tests to a list of :class:`NoiseSpec`."""
    if isinstance(tests, (str, NoiseSpec)):
        return [get_test(tests)]
    out = [get_test(t) for t in tests]
    names = [t.name for t in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"duplicate test names in {names}")
    if not out:
        raise ConfigError("no test given")
    return out
