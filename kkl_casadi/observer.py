"""The interface every state estimator implements: :class:`Observer`.

An observer maps a measurement sequence to a state-estimate sequence,
``observer.simulate(y, xhat0, dt) -> xhat``:

* ``y``: Tensor ``(B, N, ny)``, the measurements y_0 ... y_{N-1} at t_k = k·dt (or at the times
  of a recording: ``dt`` may be the N − 1 step lengths ``numpy.diff(t)``, :func:`sample_steps`);
* ``xhat0``: Tensor ``(B, nx)``, the initial guess at t_0, before y_0 (a KKL observer starts
  at z_0 = T̂(x̂_0));
* returns Tensor ``(B, N, nx)``: one estimate per sample, x̂(t_k) from y_0 ... y_k only (the
  sample alignment of docs/design.md §4, protocol version 2).  A sampled-data filter returns
  x̂_{k|k}; a continuous-time observer returns x̂(t_0) = x̂_0 and integrates each interval
  [t_k, t_{k+1}] once y_{k+1} has arrived (:func:`kkl_casadi.integrate.rollout_sampled`).

A subclass written for 0.1, which returned ``(B, N + 1, nx)`` (x̂(t_k) from y_0 ... y_{k-1}),
is still scored by :func:`~kkl_casadi.evaluation.metrics.evaluate_observers` on its first N
estimates, with a :class:`DeprecationWarning`, until 0.3.0.

NumPy arrays are accepted for ``y``, ``xhat0`` (and ``u``, ``z0``): every subclass's
``simulate`` (and ``simulate_with_cov``, ``simulate_latent``) converts them with
:func:`torch.as_tensor` — in the observer's dtype and device when it has one (a learned KKL
observer), else in those of the tensor arguments, else as float64 on the CPU — and returns a
tensor all the same.  Anything else that is not a tensor is refused with an
:class:`~kkl_casadi.errors.InputTypeError` that says how to convert it.

The learned KKL observers (:mod:`kkl_casadi.kkl`) and the baselines
(:mod:`kkl_casadi.evaluation.baselines`) all subclass it.
"""

from __future__ import annotations

import abc
import functools
import inspect
import math
from typing import Any

import numpy as np
import torch

from .errors import DataError, InputTypeError, SystemDefinitionError

Tensor = torch.Tensor

__all__ = ["Observer", "sample_steps", "step_at", "torch_model"]

#: The methods whose array arguments a subclass of :class:`Observer` accepts as NumPy arrays.
_SIMULATE_METHODS = ("simulate", "simulate_with_cov", "simulate_latent")
#: The arguments converted (the measurement, the initial guesses, the known input).
_ARRAY_ARGS = ("y", "xhat0", "z0", "u")


def _target(observer, values) -> tuple[torch.dtype | None, torch.device | None]:
    """The dtype and device arrays are converted to: the observer's own (``dtype`` and
    ``device`` attributes), else those of the first tensor argument, else None (kept)."""
    dtype = getattr(observer, "dtype", None)
    device = getattr(observer, "device", None)
    dtype = dtype if isinstance(dtype, torch.dtype) else None
    device = device if isinstance(device, torch.device) else None
    like = next((v for v in values if isinstance(v, torch.Tensor)), None)
    if like is not None:
        dtype = dtype or (like.dtype if like.is_floating_point() else None)
        device = device or like.device
    return dtype, device


def _as_tensor_args(observer, bound: inspect.BoundArguments) -> None:
    """Convert the NumPy arrays among the :data:`_ARRAY_ARGS` of ``bound`` to tensors (in
    place), in the dtype and device of :func:`_target`, else float32 for a float32 array and
    float64 for any other."""
    args = bound.arguments
    names = [k for k in _ARRAY_ARGS if isinstance(args.get(k), np.ndarray)]
    if not names:
        return
    dtype, device = _target(observer, [args.get(k) for k in _ARRAY_ARGS])
    for k in names:
        a = args[k]
        if a.dtype not in (np.float32, np.float64):
            try:
                a = a.astype(np.float64)
            except (TypeError, ValueError):
                raise InputTypeError(f"{k} must be a torch tensor of numbers; got a numpy "
                                     f"array of {a.dtype}: use torch.as_tensor({k}, "
                                     "dtype=torch.float64)") from None
        own = torch.float32 if a.dtype == np.float32 else torch.float64
        args[k] = torch.as_tensor(a, dtype=dtype or own, device=device)


def _accepting_arrays(fn):
    """Wrap a ``simulate``-like method so that its array arguments may be NumPy arrays."""
    sig = inspect.signature(fn)
    if not any(k in sig.parameters for k in _ARRAY_ARGS):
        return fn

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        if any(isinstance(v, np.ndarray) for v in (*args, *kwargs.values())):
            try:
                bound = sig.bind(self, *args, **kwargs)
            except TypeError:
                return fn(self, *args, **kwargs)  # its own message for a wrong call
            _as_tensor_args(self, bound)
            return fn(*bound.args, **bound.kwargs)
        return fn(self, *args, **kwargs)

    wrapper._accepts_arrays = True
    return wrapper


class Observer(abc.ABC):
    """Base class: a named state estimator driven by sampled measurements.

    A subclass implements :meth:`simulate`; its ``simulate`` (and ``simulate_with_cov``,
    ``simulate_latent``) then take NumPy arrays for ``y``, ``xhat0``, ``z0`` and ``u`` as
    well as tensors (converted with :func:`torch.as_tensor`, see the module docstring) and
    return tensors.
    """

    name: str = "observer"

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in _SIMULATE_METHODS:
            fn = cls.__dict__.get(name)
            if inspect.isfunction(fn) and not getattr(fn, "_accepts_arrays", False):
                setattr(cls, name, _accepting_arrays(fn))

    @abc.abstractmethod
    def simulate(self, y: Tensor, xhat0: Tensor, dt: float) -> Tensor:
        """Run the observer on ``y`` (B, N, ny) from ``xhat0`` (B, nx); return (B, N, nx), the
        estimate at each sample time from the samples up to it.

        Observers of systems with known inputs also take ``u=`` (B, N, nu), u_k held over
        [t_k, t_{k+1}] (:mod:`kkl_casadi.evaluation.inputs`)."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r})"

    def check_inputs(self, y: Tensor, xhat0: Tensor, dt: float, *, nx: int | None = None,
                     ny: int | None = None) -> None:
        """Check the arguments of :meth:`simulate` and raise :class:`DataError` if unusable.

        ``y`` must be a finite floating tensor ``(B, N, ny)`` with N >= 1, ``xhat0`` a finite
        tensor ``(B, nx)`` of the same dtype and device, ``dt`` a positive finite number or
        N − 1 of them (:func:`sample_steps`).
        """
        nx = getattr(self, "nx", None) if nx is None else nx
        ny = getattr(self, "ny", None) if ny is None else ny
        who = f"{self.name}.simulate"
        for key, val in (("y", y), ("xhat0", xhat0)):
            if not isinstance(val, torch.Tensor):
                raise not_a_tensor(who, key, val, f"(B, N, {ny if ny is not None else 'ny'})"
                                   if key == "y" else f"(B, {nx if nx is not None else 'nx'})")
            if not val.is_floating_point():
                raise DataError(f"{who}: {key} must be floating point, got {val.dtype}")
        if y.ndim != 3 or y.shape[1] < 1 or (ny is not None and y.shape[2] != ny):
            raise DataError(f"{who}: y must have shape (B, N>=1, ny={ny}), got {tuple(y.shape)}")
        if xhat0.ndim != 2 or (nx is not None and xhat0.shape[1] != nx):
            raise DataError(
                f"{who}: xhat0 must have shape (B, nx={nx}), got {tuple(xhat0.shape)}")
        if xhat0.shape[0] != y.shape[0]:
            raise DataError(f"{who}: y has {y.shape[0]} trajectories but xhat0 has "
                            f"{xhat0.shape[0]}")
        if y.dtype != xhat0.dtype or y.device != xhat0.device:
            raise DataError(f"{who}: y ({y.dtype}, {y.device}) and xhat0 ({xhat0.dtype}, "
                            f"{xhat0.device}) must share dtype and device")
        if not torch.isfinite(y).all():
            raise DataError(f"{who}: y contains NaN or inf (measurements must be finite)")
        if not torch.isfinite(xhat0).all():
            raise DataError(f"{who}: xhat0 contains NaN or inf")
        sample_steps(dt, y.shape[1], who=who)


def sample_steps(dt: Any, n_samples: int, *, who: str = "simulate") -> float | list[float]:
    """The step lengths ``t_{k+1} − t_k`` between ``n_samples`` samples, checked.

    ``dt`` is a positive finite number (uniform sampling; returned as a float) or a 1-D
    sequence, array or tensor of ``n_samples − 1`` positive finite numbers (a recording's own
    time differences, ``numpy.diff(t)``; returned as a list of floats).  Every observer's
    ``simulate`` takes either: step k, from t_k to t_{k+1}, has length ``dt[k]``.

    Raises
    ------
    DataError
        ``dt`` is neither, has the wrong length, or holds a step that is not positive.
    """
    if isinstance(dt, bool):
        raise DataError(f"{who}: dt must be a positive finite number or {n_samples - 1} step "
                        f"lengths, got {dt!r}")
    if isinstance(dt, (int, float, np.floating, np.integer)) or (
            isinstance(dt, (np.ndarray, torch.Tensor)) and dt.ndim == 0):
        h = float(dt)
        if not (math.isfinite(h) and h > 0):
            raise DataError(f"{who}: dt must be a positive finite number, got {dt!r}")
        return h
    try:
        steps = (dt.detach().cpu().double().numpy() if isinstance(dt, torch.Tensor)
                 else np.asarray(dt, dtype=float))
    except (TypeError, ValueError):
        raise DataError(f"{who}: dt must be a positive finite number or a sequence of "
                        f"{n_samples - 1} step lengths, got {type(dt).__name__}") from None
    if steps.ndim != 1 or steps.size != n_samples - 1:
        raise DataError(f"{who}: dt must hold one step length per interval, {n_samples - 1} "
                        f"for {n_samples} samples, got shape {steps.shape}")
    if n_samples == 1:
        raise DataError(f"{who}: one sample has no step: pass dt as a number (the sample "
                        "period, which the sampled-data filters weigh R with)")
    bad = np.flatnonzero(~(np.isfinite(steps) & (steps > 0)))
    if bad.size:
        raise DataError(f"{who}: the step lengths must be positive and finite; step {bad[0]} "
                        f"is {steps[bad[0]]!r} (are the sample times increasing?)")
    return steps.tolist()


def step_at(steps: float | list[float], k: int) -> float:
    """Step ``k`` of :func:`sample_steps`' result (the last step for ``k`` past it: the
    sample period of the last sample)."""
    if isinstance(steps, float):
        return steps
    return steps[min(k, len(steps) - 1)]


def not_a_tensor(who: str, key: str, value: Any, shape: str) -> InputTypeError:
    """The error for an argument ``key`` of ``who`` that is not a tensor: what it must be,
    what it is, and the conversion."""
    got = ("a numpy array" if isinstance(value, np.ndarray)
           else f"a {type(value).__name__}")
    return InputTypeError(f"{who}: {key} must be a torch tensor {shape}; got {got}: use "
                          f"torch.as_tensor({key}, dtype=torch.float64)")


def torch_model(system: Any):
    """Return the torch view (``.f``, ``.h``, ``.A``, ``.C`` modules) of ``system``.

    ``system`` is a :class:`kkl_casadi.SymbolicSystem` (its ``to_torch()`` is called) or an
    object that already has callable ``f`` and ``h`` attributes on tensors.
    """
    if hasattr(system, "to_torch"):
        return system.to_torch()
    if callable(getattr(system, "f", None)) and callable(getattr(system, "h", None)):
        return system
    raise SystemDefinitionError(
        f"{system!r} is neither a SymbolicSystem nor a torch model with f and h")
