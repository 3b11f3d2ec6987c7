"""Observers on recorded measurements: one recording, its own sample times, no simulation.

:func:`run_recording` steps every observer through the measured ``y`` at the recorded times
``t`` (irregular steps: ``dt = numpy.diff(t)``, :func:`~kkl_casadi.observer.sample_steps`),
from one initial guess (:func:`initial_guess`); :func:`score` compares the estimates with
recorded reference signals over a time window.  A measured angle (an output that is a
periodic state of the system) is unwrapped online first (:func:`unwrap_outputs`), and the
errors of periodic states are taken modulo 2π (:func:`state_error`).

:func:`kkl_casadi.estimate` and ``kkl-casadi estimate`` (:mod:`kkl_casadi.job.estimate`) are
built on these.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import casadi as ca
import numpy as np
import torch

from ..errors import ConfigError, DataError
from .metrics import as_numpy, wrap_angle

__all__ = ["Recording", "Estimates", "check_recording", "check_window", "initial_guess",
           "measured_states",
           "run_recording", "score", "state_error", "unwrap_outputs"]

TWO_PI = 2.0 * math.pi
#: the estimates of an observer with |x̂| above this, or not finite, count as diverged
DIVERGED = 1e6


@dataclass
class Recording:
    """Checked recorded data: times ``t`` (N,), outputs ``y`` (N, ny), inputs ``u`` (N, nu)
    or None."""
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray | None = None


@dataclass
class Estimates:
    """What :func:`run_recording` returns.

    Attributes
    ----------
    time : (N,) ndarray
    y : (N, ny) ndarray
        The measurements the observers ran on (periodic outputs unwrapped).
    xhat : dict name -> (N, nx) ndarray
        Each observer's estimate at each sample time, from the samples up to it.
    x0 : (nx,) ndarray
        The initial guess at ``time[0]``.
    state_names, output_names : tuple of str
    periodic : tuple of int
        Indices of the periodic states.
    diverged : list of str
        The observers whose estimate left ``|x̂| ≤ 1e6`` or became NaN.
    warnings : list of str
        Sentences about the data (samples outside the training domain).
    scores : dict or None
        What :func:`score` returned, when the caller scored the estimates.
    """
    time: np.ndarray
    y: np.ndarray
    xhat: dict
    x0: np.ndarray
    state_names: tuple
    output_names: tuple
    periodic: tuple = ()
    diverged: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    scores: dict | None = None


def measured_states(system: Any) -> dict[int, int]:
    """Output index -> state index for the outputs that are a state itself (``h_i ≡ x_j``,
    checked on the CasADi expression)."""
    x, h = getattr(system, "x", None), getattr(system, "h_expr", None)
    if x is None or h is None:
        return {}
    out = {}
    for i in range(h.numel()):
        for j in range(x.numel()):
            if ca.is_equal(h[i], x[j], 0):
                out[i] = j
                break
    return out


def _array(name: str, value: Any, shape: tuple) -> np.ndarray:
    """``value`` as a float64 array of ``shape`` (a 1-D array for one column); one-line
    errors for the wrong type, shape or a non-finite entry."""
    try:
        a = as_numpy(value)
    except (TypeError, ValueError):
        raise DataError(f"{name} must be an array of numbers, got {type(value).__name__}") \
            from None
    if len(shape) == 2 and a.ndim == 1 and shape[1] == 1:
        a = a[:, None]
    if a.shape != shape:
        raise DataError(f"{name} must have shape {shape}, got {a.shape}")
    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        where = f"sample {bad[0][0]}" + (f", column {bad[0][1]}" if a.ndim == 2 else "")
        raise DataError(f"{name} is not finite at {where} ({a[tuple(bad[0])]!r}): drop or "
                        "fill the missing samples first")
    return a


def check_recording(system: Any, t: Any, y: Any, u: Any = None) -> Recording:
    """The arrays of a recording, checked against ``system``: ``t`` (N,) finite and strictly
    increasing with N ≥ 2, ``y`` (N, ny) (or (N,) for one output), ``u`` (N, nu) for a system
    with known inputs and None otherwise."""
    try:
        tt = as_numpy(t)
    except (TypeError, ValueError):
        raise DataError(f"t must be an array of numbers, got {type(t).__name__}") from None
    if tt.ndim != 1 or tt.size < 2:
        raise DataError(f"t must be a 1-D array of at least 2 sample times, got shape "
                        f"{tt.shape}")
    t = _array("t", tt, (tt.size,))
    steps = np.diff(t)
    if not np.all(steps > 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise DataError(f"the time does not increase at sample {k + 1} ({t[k]!r} then "
                        f"{t[k + 1]!r}): sort the samples and drop repeated times")
    y = _array("y", y, (t.size, system.ny))
    nu = int(getattr(system, "nu", 0) or 0)
    if nu and u is None:
        raise DataError(f"{system.name} has {nu} known input(s) "
                        f"({', '.join(system.input_names)}): pass u (N, {nu})")
    if not nu and u is not None:
        raise DataError(f"{system.name} has no inputs; leave u out")
    u = None if u is None else _array("u", u, (t.size, nu))
    return Recording(t, y, u)


def unwrap_outputs(system: Any, y: np.ndarray) -> np.ndarray:
    """``y`` with each output that measures a periodic state unwrapped online: every sample
    moved by the multiple of 2π nearest the sample before it (so the estimate at t_k still
    uses y_0 … y_k only), the first into the branch nearest the centre of the state's domain.
    Other outputs are returned as they are."""
    y = np.array(y, dtype=float, copy=True)
    periodic = set(getattr(system, "periodic", ()))
    lo, hi = (np.asarray(b, float) for b in system.domain)
    for i, j in measured_states(system).items():
        if j not in periodic:
            continue
        col = np.unwrap(y[:, i])          # each correction from the samples before it only
        centre = 0.5 * (lo[j] + hi[j])
        col += TWO_PI * round((centre - col[0]) / TWO_PI)
        y[:, i] = col
    return y


def initial_guess(system: Any, y0: np.ndarray, x0: Any = None) -> np.ndarray:
    """The initial guess at the first sample: ``x0`` when given, else ``system.guess`` (the
    plant's documented default, by default the centre of its initial box) with every state
    that an output measures directly taken from that output's first sample ``y0``."""
    nx = system.nx
    if x0 is not None:
        return _array("x0", x0, (nx,))
    g = np.array(getattr(system, "guess", None) if getattr(system, "guess", None) is not None
                 else 0.5 * (np.asarray(system.init_box[0]) + np.asarray(system.init_box[1])),
                 dtype=float)
    for i, j in measured_states(system).items():
        g[j] = y0[i]
    return g


def _outside(system, y: np.ndarray, t: np.ndarray) -> list[str]:
    """Sentences for measured states outside the training domain."""
    lo, hi = (np.asarray(b, float) for b in system.domain)
    out = []
    for i, j in measured_states(system).items():
        bad = (y[:, i] < lo[j]) | (y[:, i] > hi[j])
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            out.append(f"{bad.sum()} of {len(t)} samples of {system.output_names[i]} lie "
                       f"outside the training domain [{lo[j]:g}, {hi[j]:g}] of "
                       f"{system.state_names[j]} (first at t = {t[k]:g}): the learned maps "
                       "were not trained there")
    return out


def run_recording(system: Any, observers: Mapping[str, Any], t: Any, y: Any, u: Any = None,
                  x0: Any = None, *, device: str = "cpu", progress: bool = False) -> Estimates:
    """Run every observer on one recording.

    Parameters
    ----------
    system : SymbolicSystem
        The model the observers were built for (its names, periodic states and guess).
    observers : mapping name -> :class:`~kkl_casadi.observer.Observer`
    t : (N,) array
        Sample times, strictly increasing (the steps may vary).
    y : (N, ny) array
        The measurements at ``t``.
    u : (N, nu) array, optional
        The known input, ``u_k`` held over [t_k, t_{k+1}] (systems with inputs).
    x0 : (nx,) array, optional
        The initial guess at ``t[0]``; default :func:`initial_guess`.

    Returns
    -------
    Estimates
    """
    if not observers:
        raise ConfigError("no observers to run: pass a mapping name -> observer")
    rec = check_recording(system, t, y, u)
    yw = unwrap_outputs(system, rec.y)
    xg = initial_guess(system, yw[0], x0)
    steps = np.diff(rec.t)
    dev = torch.device(device)
    y_t = torch.as_tensor(yw[None], dtype=torch.float64, device=dev)
    x_t = torch.as_tensor(xg[None], dtype=torch.float64, device=dev)
    u_t = (None if rec.u is None
           else torch.as_tensor(rec.u[None], dtype=torch.float64, device=dev))
    xhat, diverged = {}, []
    names = list(observers)
    if progress:
        from tqdm.auto import tqdm
        names = tqdm(names, desc="observers", unit="observer", leave=False)
    with torch.no_grad():
        for name in names:
            obs = observers[name]
            kw = {} if u_t is None else {"u": u_t}
            est = obs.simulate(y_t, x_t, steps, **kw)
            est = est.detach().cpu().double().numpy()[0]
            if not np.all(np.isfinite(est)) or np.abs(est).max() > DIVERGED:
                diverged.append(name)
            xhat[name] = est
    return Estimates(time=rec.t, y=yw, xhat=xhat, x0=xg,
                     state_names=tuple(system.state_names),
                     output_names=tuple(system.output_names),
                     periodic=tuple(getattr(system, "periodic", ())), diverged=diverged,
                     warnings=_outside(system, yw, rec.t))


def state_error(xhat: np.ndarray, x: np.ndarray, periodic: bool) -> np.ndarray:
    """``x̂ − x``, wrapped to [−π, π) for a periodic state."""
    e = np.asarray(xhat, float) - np.asarray(x, float)
    return wrap_angle(e) if periodic else e


def check_window(t: np.ndarray, window: tuple | None = None) -> tuple[float, float, np.ndarray]:
    """``(t0, t1, mask)`` of a scoring window ``(t0, t1)`` over the times ``t`` (either end
    None: from ``t[0] + 2`` s, to the end); refused if empty or holding no sample."""
    lo, hi = (None, None) if window is None else window
    t0 = t[0] + 2.0 if lo is None else float(lo)
    t1 = t[-1] if hi is None else float(hi)
    if not t0 < t1:
        raise ConfigError(f"the window must be T0:T1 with T0 < T1, got {t0:g}:{t1:g}")
    mask = (t >= t0) & (t <= t1)
    if not mask.any():
        raise ConfigError(f"the window {t0:g}:{t1:g} holds no sample of the recording "
                          f"(t from {t[0]:g} to {t[-1]:g})")
    return float(t0), float(t1), mask


def score(est: Estimates, reference: Mapping[str, Any], window: tuple | None = None,
          *, hold: float = 0.5) -> dict:
    """RMSE of every observer against recorded reference signals over a time window.

    Parameters
    ----------
    est : Estimates
    reference : mapping state name -> (N,) array
        Recorded values of states (an encoder's angle, a device's velocity estimate).
    window : (t0, t1), optional
        Default from ``time[0] + 2`` s to the end.
    hold : float
        An observer *holds* a state when its error (modulo 2π for a periodic state) stays
        below ``hold`` over the whole window.

    Returns
    -------
    dict with ``window`` ``[t0, t1]``, ``n_samples`` and ``rmse``, ``max_error``, ``held``:
    each a mapping observer -> state -> value (RMSE and the largest error over the window;
    None for a diverged observer).
    """
    t = est.time
    t0, t1, mask = check_window(t, window)
    refs = {}
    for name, values in reference.items():
        if name not in est.state_names:
            raise ConfigError(f"reference {name!r} is not a state; the states are "
                              f"{list(est.state_names)}")
        refs[name] = _array(f"reference {name}", values, (t.size,))
    rmse: dict = {}
    worst: dict = {}
    held: dict = {}
    for obs, xh in est.xhat.items():
        rmse[obs], worst[obs], held[obs] = {}, {}, {}
        for name, x in refs.items():
            j = est.state_names.index(name)
            if obs in est.diverged:
                rmse[obs][name] = worst[obs][name] = held[obs][name] = None
                continue
            e = state_error(xh[mask, j], x[mask], j in est.periodic)
            rmse[obs][name] = float(np.sqrt(np.mean(e ** 2)))
            worst[obs][name] = float(np.abs(e).max())
            held[obs][name] = bool(worst[obs][name] < hold)
    return {"window": [float(t0), float(t1)], "n_samples": int(mask.sum()), "rmse": rmse,
            "max_error": worst, "held": held, "hold": float(hold)}
