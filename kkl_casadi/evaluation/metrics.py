"""Monte-Carlo metrics of the standard evaluation protocol (docs/design.md).

* **RMSE** ``= sqrt(mean_{i, k: t_k in [15, 30]} |x̂_i(t_k) - x_i(t_k)|^2)`` over trajectories
  ``i`` and steps ``k`` in the window, plus a seeded percentile-bootstrap interval obtained by
  resampling whole trajectories.
* **Convergence time** of a trajectory: the first ``t_k`` after which ``|x̂ - x| < 0.5`` holds at
  every later sample (``inf`` if the error is not below 0.5 at the end); the metric is the
  median over trajectories (``inf``, written ``null`` in JSON, when most never converge).
* **Diverged**: number of trajectories with a non-finite ``x̂`` or ``|x̂| > 100`` at some sample.

:func:`evaluate_observers` simulates the plant once per test and runs every observer on the same
measurements, with the options of a :class:`~kkl_casadi.evaluation.protocol.Protocol`;
:func:`observed_contraction` measures how fast two latent trajectories of a KKL
observer driven by the same ``y`` approach each other, against the certified rate.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from .._deprecation import warn_once
from ..device import resolve_device
from ..errors import ConfigError, DataError, InputTypeError
from ..observer import torch_model
from .inputs import check_input, default_signal
from .plant import (
    NoiseSpec,
    PlantTrajectory,
    draw_initial_states,
    input_seed,
    n_steps_for,
    noise_seed,
    simulate_plant,
    stack_tests,
)
from .protocol import ALIGNMENT, DEFAULT_PROTOCOL, PROTOCOL_VERSION, Protocol

Tensor = torch.Tensor
log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_PROTOCOL",
    "EvaluationResult",
    "Protocol",
    "TestRun",
    "as_numpy",
    "bootstrap_rmse_ci",
    "convergence_time_median",
    "convergence_times",
    "diverged_count",
    "diverged_mask",
    "error_norm",
    "evaluate_observers",
    "observed_contraction",
    "observer_metrics",
    "per_trajectory_mse",
    "rmse",
    "window_mask",
    "wrap_angle",
    "wrap_periodic",
]

def as_numpy(a: Any) -> np.ndarray:
    """``a`` as a float64 NumPy array.

    Parameters
    ----------
    a : torch.Tensor or array_like
        A tensor (detached and copied to the CPU; any device, dtype or autograd state) or
        anything :func:`numpy.asarray` accepts.

    Returns
    -------
    numpy.ndarray
        float64 array of the same shape.
    """
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().to(torch.float64).numpy()
    return np.asarray(a, dtype=np.float64)


def _check_pair(x: Any, xhat: Any, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x, xhat, t = as_numpy(x), as_numpy(xhat), as_numpy(t).reshape(-1)
    if x.ndim != 3 or xhat.shape != x.shape:
        raise DataError(f"x and xhat must both have shape (B, K+1, nx); got {x.shape} and "
                        f"{xhat.shape}")
    if t.shape[0] != x.shape[1]:
        raise DataError(f"t has {t.shape[0]} samples but x has {x.shape[1]}")
    if not np.all(np.isfinite(x)):
        raise DataError("the true state x contains NaN or inf")
    return x, xhat, t


def error_norm(x: Any, xhat: Any) -> np.ndarray:
    """``|x̂(t_k) - x(t_k)|`` (Euclidean), shape ``(B, K+1)``; NaN where x̂ is not finite."""
    x, xhat = as_numpy(x), as_numpy(xhat)
    if x.shape != xhat.shape:
        raise DataError(f"x {x.shape} and xhat {xhat.shape} differ in shape")
    with np.errstate(over="ignore", invalid="ignore"):
        e = np.sqrt(np.sum((xhat - x) ** 2, axis=-1))
    return np.where(np.isfinite(e), e, np.nan)


def window_mask(t: Any, t_window: Sequence[float] = (15.0, 30.0)) -> np.ndarray:
    """Boolean mask of the samples with ``t_window[0] <= t_k <= t_window[1]`` (1e-9 slack)."""
    t = as_numpy(t).reshape(-1)
    lo, hi = (float(v) for v in t_window)
    if not lo <= hi:
        raise ConfigError(f"t_window must be (start, end) with start <= end, got {t_window}")
    eps = 1e-9 * max(1.0, abs(hi))
    m = (t >= lo - eps) & (t <= hi + eps)
    if not m.any():
        raise ConfigError(f"no sample falls in the RMSE window {tuple(t_window)} "
                          f"(t spans [{t[0]:g}, {t[-1]:g}])")
    return m


def per_trajectory_mse(x: Any, xhat: Any, t: Any,
                       t_window: Sequence[float] = (15.0, 30.0)) -> np.ndarray:
    """Mean over the window of ``|x̂ - x|^2`` for each trajectory, shape ``(B,)``.

    ``inf`` for a trajectory whose estimate is not finite in the window.
    """
    x, xhat, t = _check_pair(x, xhat, t)
    m = window_mask(t, t_window)
    with np.errstate(over="ignore", invalid="ignore"):
        se = np.sum((xhat[:, m] - x[:, m]) ** 2, axis=-1)
    se = np.where(np.isfinite(se), se, np.inf)
    return se.mean(axis=1)


def rmse(x: Any, xhat: Any, t: Any, t_window: Sequence[float] = (15.0, 30.0)) -> float:
    """RMSE of the protocol (docs/design.md):
    ``sqrt(mean over trajectories and window samples of |x̂ - x|^2)``.

    Every trajectory has the same samples in the window, so this is the square root of the
    mean of :func:`per_trajectory_mse`.  ``inf`` if any estimate is not finite in the window.
    """
    return float(np.sqrt(np.mean(per_trajectory_mse(x, xhat, t, t_window))))


def convergence_times(x: Any, xhat: Any, t: Any, threshold: float = 0.5) -> np.ndarray:
    """First time after which ``|x̂ - x| < threshold`` stays true, per trajectory ``(B,)``.

    ``t_j`` with ``j`` the smallest index such that ``|e(t_k)| < threshold`` for all ``k >= j``
    (``t_0`` if the error is always below); ``inf`` if the error at the last sample is not
    below the threshold (or not finite).
    """
    x, xhat, t = _check_pair(x, xhat, t)
    if not (isinstance(threshold, (int, float)) and threshold > 0):
        raise ConfigError(f"threshold must be a positive number, got {threshold!r}")
    e = error_norm(x, xhat)
    bad = ~(e < threshold)          # NaN counts as bad
    K1 = bad.shape[1]
    any_bad = bad.any(axis=1)
    last_bad = K1 - 1 - np.argmax(bad[:, ::-1], axis=1)
    out = np.zeros(bad.shape[0])
    idx = last_bad + 1
    conv = any_bad & (idx < K1)
    out[conv] = t[idx[conv]]
    out[any_bad & (idx >= K1)] = np.inf
    return out


def convergence_time_median(x: Any, xhat: Any, t: Any, threshold: float = 0.5) -> float:
    """Median over trajectories of :func:`convergence_times` (``inf`` counts as largest)."""
    return _quantile(convergence_times(x, xhat, t, threshold), 0.5)


def diverged_mask(xhat: Any, bound: float = 100.0) -> np.ndarray:
    """True for the trajectories with a non-finite ``x̂`` or ``|x̂(t_k)| > bound`` somewhere."""
    xhat = as_numpy(xhat)
    if xhat.ndim != 3:
        raise DataError(f"xhat must have shape (B, K+1, nx), got {xhat.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        nrm = np.sqrt(np.sum(xhat ** 2, axis=-1))
    return (~np.isfinite(xhat).all(axis=(1, 2))) | (np.nan_to_num(nrm, nan=np.inf) > bound
                                                    ).any(axis=1)


def diverged_count(xhat: Any, bound: float = 100.0) -> int:
    """Number of diverged trajectories (see :func:`diverged_mask`)."""
    return int(diverged_mask(xhat, bound).sum())


def bootstrap_rmse_ci(mse: Any, *, n_boot: int = 1000, level: float = 0.95,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the RMSE, resampling whole trajectories.

    For ``b = 1 .. n_boot``, draw ``B`` trajectory indices with replacement (seeded
    :class:`numpy.random.Generator`), compute ``sqrt(mean(mse[idx]))``, and return the
    ``(1 - level)/2`` and ``(1 + level)/2`` quantiles.

    Parameters
    ----------
    mse : array ``(B,)`` from :func:`per_trajectory_mse`
    n_boot : int, level : float in (0, 1), seed : int
    """
    mse = as_numpy(mse).reshape(-1)
    if mse.size == 0:
        raise DataError("bootstrap needs at least one trajectory")
    if not (0 < level < 1):
        raise ConfigError(f"level must be in (0, 1), got {level!r}")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ConfigError(f"n_boot must be a positive integer, got {n_boot!r}")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, mse.size, size=(int(n_boot), mse.size))
    stats = np.sqrt(mse[idx].mean(axis=1))
    return _quantile(stats, (1 - level) / 2), _quantile(stats, (1 + level) / 2)


def _quantile(a: np.ndarray, q: float) -> float:
    """Linear-interpolation quantile where ``inf`` entries count as the largest values.

    An interpolation that touches an ``inf`` entry returns ``inf`` (numpy would give NaN).
    """
    a = np.sort(np.asarray(a, dtype=np.float64).reshape(-1))
    pos = q * (a.size - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    if not np.isfinite(a[hi]):
        return math.inf
    return float(a[lo] + (pos - lo) * (a[hi] - a[lo]))


def observer_metrics(x: Any, xhat: Any, t: Any, *, t_window: Sequence[float] = (15.0, 30.0),
                     threshold: float = 0.5, div_bound: float = 100.0, n_boot: int = 1000,
                     ci_level: float = 0.95, seed: int = 0) -> dict:
    """All metrics of one observer on one Monte-Carlo set.

    Returns
    -------
    dict with ``rmse``, ``rmse_ci`` ([lo, hi]), ``conv_time_median``, ``diverged`` (the
    fields of docs/design.md) and ``rmse_finite`` (RMSE over the non-diverged trajectories, None if
    none), ``conv_time_q25``/``conv_time_q75``, ``converged`` (count with finite convergence
    time), ``n_traj``.
    """
    x, xhat, t = _check_pair(x, xhat, t)
    mse = per_trajectory_mse(x, xhat, t, t_window)
    ct = convergence_times(x, xhat, t, threshold)
    div = diverged_mask(xhat, div_bound)
    ok = ~div & np.isfinite(mse)
    out = {
        "rmse": float(np.sqrt(mse.mean())),
        "conv_time_median": _quantile(ct, 0.5),
        "diverged": int(div.sum()),
        "rmse_ci": list(bootstrap_rmse_ci(mse, n_boot=n_boot, level=ci_level, seed=seed)),
        "rmse_finite": float(np.sqrt(mse[ok].mean())) if ok.any() else None,
        "conv_time_q25": _quantile(ct, 0.25),
        "conv_time_q75": _quantile(ct, 0.75),
        "converged": int(np.isfinite(ct).sum()),
        "n_traj": int(x.shape[0]),
    }
    return out


class TestRun(NamedTuple):
    """The trajectories of one test: the plant and every observer's estimate."""

    __test__ = False
    plant: PlantTrajectory
    estimates: dict
    xhat0: Tensor


class EvaluationResult(NamedTuple):
    """``block``: the ``evaluation`` block of metrics.json; ``runs``: ``{test name: TestRun}``."""

    block: dict
    runs: dict


def evaluate_observers(system: Any, observers: Mapping[str, Any],
                       test: NoiseSpec | str | Sequence[NoiseSpec | str] = ("M", "W"), *,
                       protocol: Protocol | None = None, dtype: torch.dtype = torch.float64,
                       device: str | torch.device | None = None, x0: Tensor | None = None,
                       xhat0: Tensor | None = None, u: Any = None, progress: bool = True,
                       keep_trajectories: bool = True, **protocol_fields: Any
                       ) -> EvaluationResult:
    """Monte-Carlo evaluation of several observers on the same noisy plant data.

    For each test (Test M / Test W, :mod:`kkl_casadi.evaluation.plant`): draw ``x0`` and ``x̂0``
    (:func:`draw_initial_states` with ``seed``; the same for every test), simulate the plant
    once (noise seed :func:`noise_seed` ``(seed, test)``), run every observer on the same
    ``y`` from the same ``x̂0`` and compute :func:`observer_metrics`.  Each observer runs once
    on the trajectories of all tests stacked along the batch; its ``sim_seconds`` is that
    rollout's time divided by the number of tests.

    Parameters
    ----------
    system : SymbolicSystem
    observers : mapping name -> :class:`~kkl_casadi.observer.Observer` (anything with
        ``simulate(y, xhat0, dt)``)
    test : a test, its name, or a sequence of them (default both ``"M"`` and ``"W"``)
    protocol : :class:`~kkl_casadi.evaluation.protocol.Protocol`, optional
        The Monte-Carlo and metric options (default ``Protocol()``, the defaults of
        docs/design.md).
    **protocol_fields
        Fields of the protocol given one by one (``n_traj``, ``seed``, ``dt``, ``horizon``,
        ``t_window``, ``threshold``, ``div_bound``, ``n_boot``, ``ci_level``); each overrides
        the field of ``protocol``.
    u : input signal of a system with inputs: a :class:`~kkl_casadi.evaluation.inputs.
        Multisine` (or anything with its ``sample``), or a tensor ``(n_traj, K, nu)``;
        default the system's ``test_input`` or ``Multisine()``, sampled with the seed.  The
        plant and every observer are driven by the same one; refused for an autonomous
        system.
    dtype, device : where the simulation runs
    x0, xhat0 : optional explicit initial states ``(B, nx)`` (override the draw)
    progress : show a tqdm bar over the observers
    keep_trajectories : keep the estimates in ``runs`` (for figures)

    Returns
    -------
    EvaluationResult ``(block, runs)``: ``block = {"protocol": {...}, "M": {name: metrics},
    "W": {...}}``; ``runs = {"M": TestRun(plant, estimates, xhat0), ...}``.

    Raises
    ------
    ConfigError
        A keyword that is neither an argument nor a protocol field, an empty or malformed
        ``observers``, an unknown test, and the protocol values refused where they are used.
    """
    p = _resolve_protocol(protocol, protocol_fields, system)
    tests = _with_protocol_noise(stack_tests(test), p)
    device = None if device is None else resolve_device(device)
    _check_observers(observers)
    x0, xhat0, n_traj = _initial_states(system, p, x0, xhat0, dtype, device)
    u_sig, u_desc = _input_signal(system, u, n_traj, n_steps_for(p.dt, p.horizon) + 1,
                                  p.dt, p.seed, x0)
    block: dict = {"protocol": _protocol_block(p, n_traj, tests, u_desc)}
    plants = _simulate_plants(system, x0, tests, p, u_sig)
    plants, xhat0 = _finite_plants(system, plants, xhat0, block["protocol"])
    periodic = tuple(getattr(system, "periodic", ()) or ())
    if periodic:
        block["protocol"]["periodic"] = [system.state_names[j] for j in periodic]
    res, estimates = _run_observers(observers, tests, plants, xhat0, p, progress=progress,
                                    keep_trajectories=keep_trajectories, periodic=periodic)
    runs: dict = {}
    for spec, plant in zip(tests, plants):
        block[spec.name] = res[spec.name]
        block["protocol"].setdefault("left_domain", {})[spec.name] = \
            plant.summary()["left_domain"]
        runs[spec.name] = TestRun(plant=plant, estimates=estimates[spec.name], xhat0=xhat0)
    return EvaluationResult(block=block, runs=runs)


def _resolve_protocol(protocol: Protocol | None, fields: Mapping[str, Any],
                      system: Any = None) -> Protocol:
    """``protocol`` (default the system's own, ``system.protocol`` over ``Protocol()``) with
    the fields given as keywords replaced."""
    if protocol is None:
        protocol = Protocol.from_dict(getattr(system, "protocol", None) or {})
    elif not isinstance(protocol, Protocol):
        raise InputTypeError(f"protocol must be a Protocol, got {type(protocol).__name__}")
    return protocol.replace(**fields) if fields else protocol


def _with_protocol_noise(tests: Sequence[NoiseSpec], p: Protocol) -> list[NoiseSpec]:
    """The tests with the protocol's noise levels: ``p.sigma_v`` for every test with
    measurement noise, ``p.sigma_w`` for every test with process noise (None keeps the
    test's own)."""
    out = []
    for spec in tests:
        changes = {k: float(getattr(p, k)) for k in ("sigma_v", "sigma_w")
                   if getattr(p, k) is not None and getattr(spec, k) > 0}
        if changes:
            desc = ", ".join(f"{k} = {v:g} in place of {getattr(spec, k):g}"
                             for k, v in changes.items())
            spec = dataclasses.replace(spec, **changes,
                                       description=f"{spec.description}; the protocol sets "
                                                   f"{desc}")
        out.append(spec)
    return out


def _check_observers(observers: Any) -> None:
    """Refuse anything but a non-empty mapping of objects with a ``simulate`` method."""
    if not isinstance(observers, Mapping) or not observers:
        raise ConfigError("observers must be a non-empty mapping name -> Observer")
    for name, obs in observers.items():
        if not callable(getattr(obs, "simulate", None)):
            raise ConfigError(f"observer {name!r} has no simulate(y, xhat0, dt) method")


def _initial_states(system: Any, p: Protocol, x0: Tensor | None, xhat0: Tensor | None,
                    dtype: torch.dtype, device: torch.device | None
                    ) -> tuple[Tensor, Tensor, int]:
    """The initial states ``(x0, x̂0)``, drawn with the protocol's seed unless both are
    given, and the number of trajectories."""
    if (x0 is None) != (xhat0 is None):
        raise ConfigError("give both x0 and xhat0, or neither")
    if x0 is None:
        x0, xhat0 = draw_initial_states(system, p.n_traj, p.seed, dtype=dtype, device=device)
        return x0, xhat0, p.n_traj
    for key, val in (("x0", x0), ("xhat0", xhat0)):
        if not isinstance(val, torch.Tensor) or val.ndim != 2 or val.shape[1] != system.nx:
            raise DataError(f"{key} must be a tensor (B, nx={system.nx})")
    if x0.shape != xhat0.shape:
        raise DataError(f"x0 {tuple(x0.shape)} and xhat0 {tuple(xhat0.shape)} differ")
    x0 = x0.to(dtype=dtype, device=device)
    xhat0 = xhat0.to(dtype=dtype, device=device)
    return x0, xhat0, x0.shape[0]


def _protocol_block(p: Protocol, n_traj: int, tests: Sequence[NoiseSpec],
                    u_desc: dict | None) -> dict:
    """The ``protocol`` block of metrics.json (``left_domain`` is added per test later)."""
    out = {
        "dt": p.dt, "horizon": p.horizon, "n_traj": int(n_traj), "seed": p.seed,
        "t_window": list(p.t_window), "conv_threshold": p.threshold, "div_bound": p.div_bound,
        "bootstrap": {"n_boot": p.n_boot, "level": p.ci_level},
        "version": PROTOCOL_VERSION, "plant_substeps": int(p.plant_substeps),
        "alignment": ALIGNMENT,
        "integrator": (f"plant: RK4 in {int(p.plant_substeps)} substeps per sample, process "
                       "noise held per sample; continuous-time observers: RK4 per sample "
                       "interval, y linear between y_k and y_{k+1}, u_k held"),
        "x0": "uniform in init_box, x̂0 independent uniform in init_box",
        "tests": {s.name: s.to_dict() for s in tests}}
    if u_desc is not None:
        out["input"] = u_desc
    return out


def _simulate_plants(system: Any, x0: Tensor, tests: Sequence[NoiseSpec], p: Protocol,
                     u_sig: Tensor | None) -> list[PlantTrajectory]:
    """One plant simulation per test from the same ``x0`` and input, with the test's noise
    seed."""
    model = torch_model(system)
    plants = []
    for spec in tests:
        t0 = time.perf_counter()
        plant = simulate_plant(system, x0, spec, dt=p.dt, horizon=p.horizon,
                               seed=noise_seed(p.seed, spec), model=model, u=u_sig,
                               substeps=p.plant_substeps)
        log.info("test %s: plant simulated (%d traj x %d steps) in %.2f s, %d left domain",
                 spec.name, plant.n_traj, plant.n_steps, time.perf_counter() - t0,
                 int(plant.left_domain.sum()))
        plants.append(plant)
    return plants


def _finite_plants(system: Any, plants: Sequence[PlantTrajectory], xhat0: Tensor,
                   protocol: dict) -> tuple[list[PlantTrajectory], Tensor]:
    """The plant trajectories whose state stayed finite in every test (the same initial states
    in each), and their initial guesses: a model that blows up under a test's noise (a pole
    of f crossed) gives no truth to score against.  Those left out are counted per test in
    ``protocol["plant_nonfinite"]`` and named in a warning."""
    ok = torch.stack([pl.finite for pl in plants]).all(dim=0)
    if bool(ok.all()):
        return list(plants), xhat0
    counts = {pl.test.name: int((~pl.finite).sum()) for pl in plants}
    name = getattr(system, "name", "system")
    if not bool(ok.any()):
        raise DataError(f"{name}: every plant trajectory became non-finite (per test: "
                        + ", ".join(f"Test {k} {v}" for k, v in counts.items())
                        + "); shrink init_box or the noise levels, or check f")
    log.warning("%s: plant trajectories that became non-finite (%s of %d) are left out of "
                "every observer's score, in every test; %d scored", name,
                ", ".join(f"Test {k}: {v}" for k, v in counts.items() if v), ok.numel(),
                int(ok.sum()))
    protocol["plant_nonfinite"] = counts
    protocol["n_traj_scored"] = int(ok.sum())
    return [pl.subset(ok) for pl in plants], xhat0[ok]


def _run_observers(observers: Mapping[str, Any], tests: Sequence[NoiseSpec],
                   plants: Sequence[PlantTrajectory], xhat0: Tensor, p: Protocol, *,
                   progress: bool, keep_trajectories: bool,
                   periodic: Sequence[int] = ()) -> tuple[dict, dict]:
    """Run every observer and score it on every test: ``({test: {name: metrics}},
    {test: {name: x̂}})`` (no estimates unless ``keep_trajectories``)."""
    from tqdm.auto import tqdm

    # every observer runs once on the measurements of all tests stacked along the batch: the
    # trajectories are independent, and one rollout of len(tests) * B pays the per-step cost
    # of the small tensors once instead of once per test
    n_b = xhat0.shape[0]
    y_all = torch.cat([pl.y for pl in plants])
    u_all = None if plants[0].u is None else torch.cat([pl.u for pl in plants])
    xhat0_all = xhat0.repeat(len(plants), 1)
    res: dict = {spec.name: {} for spec in tests}
    estimates: dict = {spec.name: {} for spec in tests}
    bar = tqdm(total=len(observers), desc="evaluate", disable=not progress, leave=False)
    try:
        for name, obs in observers.items():
            bar.set_postfix_str(name)
            xh_all, secs = _rollout(name, obs, plants, y_all, u_all, xhat0_all, p.dt)
            for k, (spec, plant) in enumerate(zip(tests, plants)):
                # periodic states on the branch nearest the truth: every metric, the
                # yardstick's ratios and the figures see errors modulo 2π
                xh = wrap_periodic(plant.x, xh_all[k * n_b:(k + 1) * n_b], periodic,
                                   p.div_bound)
                m = _score(plant, xh, p)
                m["sim_seconds"] = secs
                res[spec.name][name] = m
                if keep_trajectories:
                    estimates[spec.name][name] = xh.detach()
                log.info("test %s %-15s rmse %.4f [%.4f, %.4f] conv %.2f s diverged %d "
                         "(%.2f s)", spec.name, name, m["rmse"], *m["rmse_ci"],
                         m["conv_time_median"], m["diverged"], secs)
            bar.update(1)
    finally:
        bar.close()
    return res, estimates


def _rollout(name: str, obs: Any, plants: Sequence[PlantTrajectory], y_all: Tensor,
             u_all: Tensor | None, xhat0_all: Tensor, dt: float) -> tuple[Tensor, float]:
    """One observer on the stacked measurements: its estimates (shape checked) and its time
    per test."""
    t1 = time.perf_counter()
    xh_all = (obs.simulate(y_all, xhat0_all, dt) if u_all is None
              else obs.simulate(y_all, xhat0_all, dt, u=u_all))
    secs = (time.perf_counter() - t1) / len(plants)
    want = (y_all.shape[0], *plants[0].x.shape[1:])
    if isinstance(xh_all, torch.Tensor) and xh_all.ndim == 3 \
            and tuple(xh_all.shape) == (want[0], want[1] + 1, want[2]):
        xh_all = _old_alignment(name, obs, xh_all)
    if not isinstance(xh_all, torch.Tensor) or tuple(xh_all.shape) != want:
        raise DataError(f"observer {name!r} returned shape "
                        f"{tuple(getattr(xh_all, 'shape', ()))}, expected {want}")
    return xh_all, secs


def _old_alignment(name: str, obs: Any, xh: Tensor) -> Tensor:
    """The estimates of an observer written for the 0.1 alignment (``N + 1`` estimates for
    ``N`` samples, the one at t_k from ``y_0 … y_{k-1}``), cut to the N sample times, with a
    deprecation warning: they carry the one-sample lag of a held measurement."""
    warn_once(
        f"alignment:{type(obs).__qualname__}",
        f"observer {name!r} ({type(obs).__name__}.simulate) returned one estimate more than "
        "there are samples: the 0.1 alignment (x̂ at t_k from y_0 … y_{k-1}). Return "
        "(B, N, nx), the estimate at t_k from y_0 … y_k (docs/design.md, 'Sample "
        "alignment'); its first N estimates are scored, with their lag",
        stacklevel=4)
    return xh[:, :-1]


def wrap_angle(e):
    """An angle difference wrapped to [−π, π): NumPy arrays, tensors or floats (``%`` takes
    the sign of the divisor in both)."""
    return (e + math.pi) % (2 * math.pi) - math.pi


def wrap_periodic(x: Tensor, xhat: Tensor, periodic: Sequence[int],
                  div_bound: float | None = None) -> Tensor:
    """``xhat`` with each periodic state moved by the multiple of 2π that brings it nearest
    ``x`` (its error wrapped to [−π, π)): the estimate that the metrics score.  With
    ``div_bound``, the trajectories that diverged (:func:`diverged_mask` of the raw estimate)
    are left as they are, so that wrapping never hides a divergence."""
    if not periodic:
        return xhat
    idx = list(periodic)
    out = xhat.clone()
    wrapped = x[..., idx].to(xhat) + wrap_angle(xhat[..., idx] - x[..., idx].to(xhat))
    if div_bound is not None:
        keep = torch.as_tensor(diverged_mask(xhat, div_bound), device=xhat.device)
        wrapped = torch.where(keep[:, None, None], xhat[..., idx], wrapped)
    out[..., idx] = wrapped
    return out


def _score(plant: PlantTrajectory, xh: Tensor, p: Protocol) -> dict:
    """:func:`observer_metrics` of one estimate with the protocol's options (``xh`` with its
    periodic states already wrapped, :func:`wrap_periodic`)."""
    return observer_metrics(plant.x, xh, plant.t, t_window=p.t_window, threshold=p.threshold,
                            div_bound=p.div_bound, n_boot=p.n_boot, ci_level=p.ci_level,
                            seed=p.seed)


def _input_signal(system, u, n_traj, n_steps, dt, seed, like):
    """The known input of the evaluation (None for an autonomous system) and its description
    for the protocol block."""
    if not getattr(system, "nu", 0):
        if u is not None:
            raise ConfigError(f"{getattr(system, 'name', 'the system')} has no inputs; drop u")
        return None, None
    if u is None:
        u = default_signal(system)
    if isinstance(u, Tensor):
        desc = {"kind": "tensor", "shape": list(u.shape)}
    elif callable(getattr(u, "sample", None)):
        desc = dict(u.to_dict()) if hasattr(u, "to_dict") else {"kind": type(u).__name__}
        desc["seed"] = int(seed)
        u = u.sample(system, n_traj, n_steps, dt, seed=input_seed(seed),
                     dtype=like.dtype, device=like.device)
    else:
        raise ConfigError(f"u must be a Multisine (or anything with .sample) or a tensor, got "
                          f"{type(u).__name__}")
    return check_input(system, u, n_traj, n_steps, like=like), desc


def _certificate(observer: Any, certificate: Any):
    if certificate is not None:
        return certificate
    for obj in (observer, getattr(observer, "phi", None)):
        fn = getattr(obj, "certificate", None)
        if callable(fn):
            return fn()
    rate = getattr(observer, "certified_rate", None)
    return (None, rate) if rate is not None else (None, None)


def observed_contraction(observer: Any, y: Tensor, z0a: Tensor, z0b: Tensor, dt: float, *,
                         certificate: Any = None, t_skip: float = 0.0,
                         floor: float = 1e-10, u: Tensor | None = None) -> dict:
    """Contraction of the latent dynamics observed along trajectories, vs the certified rate.

    Two latent trajectories ``z_a, z_b`` driven by the same ``y``
    (``observer.simulate_latent(y, z0, dt) -> (B, N, nz)``).  With the certificate
    ``(P, rate)`` of eq:contraction_latent_dynamics (``P dφ/dz + dφ/dzᵀ P <= -2 rate P``), the
    distance ``d(t) = |z_a - z_b|_P`` satisfies ``d(t) <= d(0) e^{-rate t}``.  The measured decay
    rate of a trajectory is
    ``-(log d(t_end) - log d(t_start)) / (t_end - t_start)`` (``t_end``: last sample before
    ``d`` falls below ``floor * d(0)``).

    Parameters
    ----------
    observer : has ``simulate_latent``; ``certificate()`` (on itself or ``.phi``) gives
        ``(P, rate)`` unless ``certificate`` is passed
    y : Tensor ``(B, N, ny)``; z0a, z0b : Tensor ``(B, nz)``
    dt : float; t_skip : ignore ``t < t_skip`` for the fitted rate; floor : relative floor
    u : Tensor ``(B, N, nu)``, optional
        The known input driving both trajectories (an observer of a system with inputs).

    Returns
    -------
    dict with ``certified_rate``, ``observed_rate_min`` / ``observed_rate_median`` (over
    trajectories), ``bound_holds`` (``d(t_k) <= d(0) e^{-rate t_k}`` up to 1e-6 relative at
    every sample, None without a rate), ``max_bound_ratio`` and ``d`` (numpy ``(B, N)``).
    """
    if not callable(getattr(observer, "simulate_latent", None)):
        raise ConfigError(f"{observer!r} has no simulate_latent(y, z0, dt) method")
    for key, val in (("z0a", z0a), ("z0b", z0b)):
        if not isinstance(val, torch.Tensor) or val.ndim != 2:
            raise DataError(f"{key} must be a tensor (B, nz)")
    if z0a.shape != z0b.shape:
        raise DataError(f"z0a {tuple(z0a.shape)} and z0b {tuple(z0b.shape)} differ")
    if not isinstance(y, torch.Tensor) or y.ndim != 3 or y.shape[0] != z0a.shape[0]:
        raise DataError("y must be a tensor (B, K, ny) with the batch size of z0a")
    if not torch.isfinite(y).all():
        raise DataError("y contains NaN or inf")
    P, rate = _certificate(observer, certificate)
    kw = {} if u is None else {"u": u}
    with torch.no_grad():
        za = observer.simulate_latent(y, z0a, dt, **kw)
        zb = observer.simulate_latent(y, z0b, dt, **kw)
    dz = as_numpy(za - zb)
    if P is None:
        d = np.sqrt(np.sum(dz ** 2, axis=-1))
    else:
        Pn = as_numpy(P)
        d = np.sqrt(np.maximum(np.einsum("bki,ij,bkj->bk", dz, Pn, dz), 0.0))
    t = np.arange(d.shape[1]) * float(dt)
    d0 = d[:, :1]
    if np.any(d0 <= 0):
        raise DataError("z0a and z0b must differ for every trajectory")
    rel = d / d0
    start = int(np.searchsorted(t, t_skip - 1e-12))
    rates = []
    for i in range(d.shape[0]):
        above = np.nonzero(rel[i, start:] > floor)[0]
        end = start + (above[-1] if above.size else 0)
        if end <= start:
            rates.append(np.inf)
            continue
        rates.append(-(np.log(d[i, end]) - np.log(d[i, start])) / (t[end] - t[start]))
    rates = np.asarray(rates)
    out = {"certified_rate": None if rate is None else float(rate),
           "observed_rate_min": float(np.min(rates)),
           "observed_rate_median": float(np.median(rates)),
           "metric": "P" if P is not None else "euclidean", "d": d}
    if rate is not None:
        ratio = rel / np.exp(-float(rate) * t)[None, :]
        out["max_bound_ratio"] = float(np.max(ratio))
        out["bound_holds"] = bool(np.all(ratio <= 1.0 + 1e-6))
    else:
        out["max_bound_ratio"] = None
        out["bound_holds"] = None
    return out
