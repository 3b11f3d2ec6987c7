"""Known input signals u(t) for systems with inputs, and their checks.

A system with inputs (``SymbolicSystem(..., u=, input_domain=)``) is driven, in the plant and
in every observer, by the same sampled signal ``u_k = u(t_k)``, held over ``[t_k, t_{k+1}]``
(a zero-order-hold actuator; the measurement, by contrast, is a sample at each t_k).  A
signal is a tensor ``(B, N, nu)``, one sample per sample time; this module makes
the protocol's default one, :class:`Multisine`, and checks any signal against the system
(:func:`check_input`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, DataError
from ..seeding import check_seed
from ..seeding import generator as _seeded

Tensor = torch.Tensor

__all__ = ["Constant", "Multisine", "check_input", "default_signal", "parse_input",
           "signal_from_dict"]


@dataclasses.dataclass(frozen=True)
class Multisine:
    """``u_i(t) = c_i + r_i · Σ_k a_k sin(2π f_k t + φ_{b,i,k}) / Σ_k a_k`` inside ``U``.

    ``c``, ``r`` are the centre and ``fill`` × half-width of the input box, so the signal stays
    inside ``U`` for every phase; the phases ``φ`` are drawn per trajectory and channel from the
    seed (uniform in [0, 2π)), so trajectories see different inputs and a seed gives the same
    ones on every device.

    Parameters
    ----------
    freqs : tuple of float
        Frequencies in Hz (per time unit of the system).
    amps : tuple of float, optional
        Relative amplitudes (default all 1).
    fill : float
        Share of the input box's half-width used, in (0, 1].
    """

    freqs: tuple[float, ...] = (0.05, 0.11, 0.23, 0.37)
    amps: tuple[float, ...] | None = None
    fill: float = 0.9

    def __post_init__(self):
        f = tuple(float(v) for v in self.freqs)
        if not f or not all(math.isfinite(v) and v > 0 for v in f):
            raise ConfigError(f"Multisine frequencies must be positive numbers, got "
                              f"{self.freqs!r}")
        a = tuple(float(v) for v in (self.amps or (1.0,) * len(f)))
        if len(a) != len(f) or not all(math.isfinite(v) and v >= 0 for v in a) or sum(a) == 0:
            raise ConfigError(f"Multisine amps must be {len(f)} non-negative numbers, not all "
                              f"zero, got {self.amps!r}")
        if not (0 < float(self.fill) <= 1):
            raise ConfigError(f"Multisine fill must be in (0, 1], got {self.fill!r}")
        object.__setattr__(self, "freqs", f)
        object.__setattr__(self, "amps", a)

    def sample(self, system: Any, n_traj: int, n_steps: int, dt: float, *, seed: int = 0,
               dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``u_k = u(k dt)``, ``k = 0 .. n_steps − 1``, as a tensor ``(n_traj, n_steps, nu)``."""
        lo, hi = _input_box(system)
        nu = lo.size
        g = _seeded(check_seed(seed))
        phase = 2 * math.pi * torch.rand((int(n_traj), nu, len(self.freqs)), generator=g,
                                         dtype=torch.float64)
        t = torch.arange(int(n_steps), dtype=torch.float64) * float(dt)
        f = torch.as_tensor(self.freqs, dtype=torch.float64)
        a = torch.as_tensor(self.amps, dtype=torch.float64)
        waves = torch.sin(2 * math.pi * f * t[:, None, None, None] + phase)  # (K, B, nu, F)
        s = (waves * a).sum(-1) / a.sum()                                      # in [−1, 1]
        c = torch.as_tensor(0.5 * (lo + hi))
        r = torch.as_tensor(0.5 * (hi - lo)) * float(self.fill)
        u = (c + r * s).permute(1, 0, 2)
        return u.to(dtype=dtype, device=device)

    def to_dict(self) -> dict:
        return {"kind": "multisine", "freqs": list(self.freqs), "amps": list(self.amps),
                "fill": float(self.fill)}


@dataclasses.dataclass(frozen=True)
class Constant:
    """``u(t) ≡ value`` (one number per input channel): a set point, or the unforced reference
    of a forced plant (``Constant((0.0,))`` for forced Van der Pol)."""

    value: tuple[float, ...]

    def __post_init__(self):
        v = tuple(float(a) for a in np.atleast_1d(np.asarray(self.value, float)))
        if not v or not all(math.isfinite(a) for a in v):
            raise ConfigError(f"Constant input must be finite numbers, got {self.value!r}")
        object.__setattr__(self, "value", v)

    def sample(self, system: Any, n_traj: int, n_steps: int, dt: float, *, seed: int = 0,
               dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """``u_k = value`` as a tensor ``(n_traj, n_steps, nu)``."""
        lo, _ = _input_box(system)
        if len(self.value) != lo.size:
            raise ConfigError(f"Constant input has {len(self.value)} value(s), the system "
                              f"{lo.size} input(s)")
        u = torch.as_tensor(self.value, dtype=torch.float64)
        return u.expand(int(n_traj), int(n_steps), lo.size).to(dtype=dtype, device=device)

    def to_dict(self) -> dict:
        return {"kind": "constant", "value": list(self.value)}


def default_signal(system: Any):
    """The test signal of a system with inputs when none is given: its own ``test_input``,
    else ``Multisine()``."""
    return getattr(system, "test_input", None) or Multisine()


def parse_input(spec: str):
    """A test signal from its command-line form.

    ``multisine`` (the default signal), ``multisine:F1,F2,...`` (frequencies in Hz, optional
    ``@FILL``), or ``constant:V1,V2,...`` (one value per input).

    Raises
    ------
    ConfigError
        An unknown kind or numbers that do not parse.
    """
    kind, _, rest = str(spec).strip().partition(":")
    try:
        if kind == "multisine":
            if not rest:
                return Multisine()
            freqs, _, fill = rest.partition("@")
            return Multisine(freqs=tuple(float(f) for f in freqs.split(",")),
                             fill=float(fill) if fill else 0.9)
        if kind == "constant" and rest:
            return Constant(tuple(float(v) for v in rest.split(",")))
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"cannot read the input signal {spec!r}: {exc}") from None
    raise ConfigError(f"unknown input signal {spec!r}; give multisine, multisine:F1,F2,...[@FILL]"
                      " or constant:V1,...")


def signal_from_dict(desc: dict):
    """The signal that :meth:`Multisine.to_dict` / :meth:`Constant.to_dict` describe."""
    kind = desc.get("kind")
    if kind == "multisine":
        return Multisine(freqs=tuple(desc["freqs"]), amps=tuple(desc["amps"]),
                         fill=desc["fill"])
    if kind == "constant":
        return Constant(tuple(desc["value"]))
    raise ConfigError(f"unknown input signal record {desc!r}")


def _input_box(system: Any) -> tuple[np.ndarray, np.ndarray]:
    box = getattr(system, "input_domain", None)
    if box is None or not getattr(system, "nu", 0):
        raise ConfigError(f"{getattr(system, 'name', 'the system')} has no inputs (u=None); "
                          "an input signal is only for systems declared with u= and "
                          "input_domain=")
    return (np.asarray(box[0], float).reshape(-1), np.asarray(box[1], float).reshape(-1))


def check_input(system: Any, u: Any, n_traj: int, n_steps: int, *,
                like: Tensor | None = None) -> Tensor | None:
    """Check a signal for ``system`` and return it on the dtype/device of ``like``.

    ``None`` is the only valid signal of an autonomous system; a system with inputs needs a
    finite tensor ``(n_traj, n_steps, nu)`` whose every sample lies in ``input_domain``.

    Raises
    ------
    DataError
        Missing, superfluous, mis-shaped, non-finite or out-of-domain input.
    """
    nu = int(getattr(system, "nu", 0) or 0)
    name = getattr(system, "name", "the system")
    if nu == 0:
        if u is not None:
            raise DataError(f"{name} has no inputs, but an input signal u was given; drop it "
                            "(or declare the system with u= and input_domain=)")
        return None
    if u is None:
        raise DataError(f"{name} has {nu} known input(s): pass u, a tensor (B, N, {nu}) "
                        "(e.g. evaluation.inputs.Multisine().sample(...))")
    if not isinstance(u, Tensor):
        raise DataError(f"u must be a torch.Tensor (B, K, {nu}), got {type(u).__name__}")
    if u.ndim != 3 or tuple(u.shape) != (int(n_traj), int(n_steps), nu):
        raise DataError(f"u must have shape ({n_traj}, {n_steps}, nu={nu}) — one sample per "
                        f"sample time and trajectory — got {tuple(u.shape)}")
    if not u.is_floating_point():
        raise DataError(f"u must be floating point, got {u.dtype}")
    if not torch.isfinite(u).all():
        raise DataError("u contains NaN or inf (inputs must be finite)")
    lo, hi = _input_box(system)
    ud = u.detach().to("cpu", torch.float64)
    tol = 1e-9 * np.maximum(1.0, np.abs(np.concatenate([lo, hi]))).max()
    below = ud < torch.as_tensor(lo) - tol
    above = ud > torch.as_tensor(hi) + tol
    if bool(below.any() or above.any()):
        k = int((below | above).any(-1).any(0).nonzero()[0])
        raise DataError(f"u leaves input_domain {lo.tolist()}..{hi.tolist()} (first at step "
                        f"{k}: u in [{float(ud.min()):.4g}, {float(ud.max()):.4g}]); scale the "
                        "signal or widen input_domain")
    if like is not None:
        u = u.to(dtype=like.dtype, device=like.device)
    return u
