"""The options of the standard evaluation protocol (docs/design.md) as one value.

It lives with the option tables, below the systems, so that a plant may carry its own
(:class:`~kkl_casadi.SymbolicSystem` ``protocol=``, checked here); the evaluation imports it
as :mod:`kkl_casadi.evaluation.protocol`.

:class:`Protocol` is what :func:`~kkl_casadi.evaluation.metrics.evaluate_observers` measures
and how: the Monte-Carlo draw (``n_traj``, ``seed``), the simulation grid (``dt``,
``horizon``) and the metric options (RMSE window, convergence threshold, divergence bound,
bootstrap).  Its defaults are the protocol's; :data:`DEFAULT_PROTOCOL` gives them under the
key names of the ``protocol`` block of metrics.json.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError

__all__ = ["ALIGNMENT", "DEFAULT_PROTOCOL", "PROTOCOL_VERSION", "Protocol",
           "check_plant_protocol", "check_protocol_versions", "protocol_version"]

#: Version of the evaluation protocol, written to run.json and metrics.json.  Version 2 (0.2.0):
#: measurements at every sample t_0 … t_K and one estimate per sample from y_0 … y_k, the
#: continuous-time observers integrating with y linear between samples, the plant in
#: substeps, ``ekf`` the sampled-data EKF.  Version 1 (0.1, no key written): y held over each
#: step, the estimate at t_k from y_0 … y_{k-1}, plant and observers on one RK4 grid, ``ekf``
#: the continuous-time EKF.  Numbers of different versions are not comparable.
PROTOCOL_VERSION = 2

#: The sample alignment of version 2, as the protocol block of metrics.json states it.
ALIGNMENT = ("y_k at t_k = k dt, k = 0..K; the estimate at t_k uses y_0..y_k; x̂(t_0) = x̂0 "
             "for continuous-time observers, x̂_{0|0} for the sampled-data filters")


@dataclass(frozen=True)
class Protocol:
    """The options of a Monte-Carlo evaluation of observers (defaults of docs/design.md).

    Attributes
    ----------
    n_traj : int
        Trajectories per test (replaced by the batch of explicit initial states).
    seed : int
        Seed of the initial states, the noise, the input and the bootstrap.
    dt, horizon : float
        Step and length of the simulation (s).
    t_window : (start, end)
        Window of the RMSE (s, both ends included).
    threshold : float
        Convergence threshold on ``|x̂ - x|``.
    div_bound : float
        ``|x̂|`` above which a trajectory counts as diverged.
    n_boot, ci_level : int, float
        Bootstrap resamples and level of the RMSE interval.
    plant_substeps : int
        RK4 steps of the plant per sample interval (finer than any estimator's step).
    sigma_v, sigma_w : float or None
        The noise levels of Test M (measurement, std of v_k) and Test W (process, std of
        each entry of w_k); None keeps the tests' own (0.5 and 0.25).  A plant with its own
        protocol sets them to its sensors' and disturbances' scale.

    The values are stored as given and checked where they are used, with the messages of
    :mod:`kkl_casadi.evaluation.metrics`.
    """

    n_traj: int = 100
    seed: int = 0
    dt: float = 0.01
    horizon: float = 30.0
    t_window: Sequence[float] = (15.0, 30.0)
    threshold: float = 0.5
    div_bound: float = 100.0
    n_boot: int = 1000
    ci_level: float = 0.95
    plant_substeps: int = 10
    sigma_v: float | None = None
    sigma_w: float | None = None

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The names of the fields, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Protocol:
        """A protocol from ``{field: value}`` (missing fields keep their defaults).

        Raises
        ------
        ConfigError
            A key is not a field of the protocol.
        """
        return cls().replace(**dict(values))

    def replace(self, **changes: Any) -> Protocol:
        """A copy with the given fields changed.

        Raises
        ------
        ConfigError
            A name is not a field of the protocol.
        """
        unknown = sorted(set(changes) - set(self.field_names()))
        if unknown:
            raise ConfigError(f"unknown protocol option(s) {', '.join(map(repr, unknown))}; "
                              f"the protocol's options are {', '.join(self.field_names())}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """``{field: value}`` in declaration order."""
        return {name: getattr(self, name) for name in self.field_names()}


_DEFAULT = Protocol()

#: The fields a plant may set in its own protocol (the Monte-Carlo draw and the bootstrap
#: stay the run's).
PLANT_FIELDS = ("dt", "horizon", "t_window", "threshold", "div_bound", "plant_substeps",
                "sigma_v", "sigma_w")


def check_plant_protocol(values: Mapping[str, Any] | None, error=ConfigError) -> dict:
    """A plant's own protocol ``{field: value}`` checked: fields of :data:`PLANT_FIELDS`,
    positive numbers (``t_window`` two increasing times within the horizon); returned as a
    plain dict (empty for None)."""
    if values is None:
        return {}
    if not isinstance(values, Mapping):
        raise error(f"protocol must be a dict of protocol options, got {values!r}")
    unknown = sorted(set(values) - set(PLANT_FIELDS))
    if unknown:
        raise error(f"protocol: unknown option(s) {', '.join(map(repr, unknown))}; a plant "
                    f"may set {', '.join(PLANT_FIELDS)}")
    out = {}
    for key, v in values.items():
        if key == "t_window":
            try:
                lo, hi = (float(a) for a in v)
            except (TypeError, ValueError):
                raise error(f"protocol: t_window must be (start, end) in seconds, got {v!r}") \
                    from None
            out[key] = (lo, hi)
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or \
                v != v or v == float("inf"):
            raise error(f"protocol: {key} must be a positive finite number, got {v!r}")
        out[key] = int(v) if key == "plant_substeps" else float(v)
    horizon = out.get("horizon", _DEFAULT.horizon)
    lo, hi = out.get("t_window", _DEFAULT.t_window)
    if not 0 <= lo < hi <= horizon:
        raise error(f"protocol: t_window ({lo:g}, {hi:g}) must be increasing times within the "
                    f"horizon 0..{horizon:g}")
    return out

#: Defaults of the standard protocol, under the key names of the ``protocol`` block of
#: metrics.json (``conv_threshold`` is the field ``threshold``).
DEFAULT_PROTOCOL = {"dt": _DEFAULT.dt, "horizon": _DEFAULT.horizon, "n_traj": _DEFAULT.n_traj,
                    "t_window": _DEFAULT.t_window, "conv_threshold": _DEFAULT.threshold,
                    "div_bound": _DEFAULT.div_bound, "n_boot": _DEFAULT.n_boot,
                    "ci_level": _DEFAULT.ci_level}


def protocol_version(block: Mapping[str, Any] | None) -> int:
    """The protocol version of a metrics.json (or its ``evaluation`` / ``protocol`` block, or a
    run.json): its ``protocol_version`` / ``version`` key, 1 where there is none (0.1)."""
    if not isinstance(block, Mapping):
        return 1
    if "protocol_version" in block:
        return int(block["protocol_version"])
    for key in ("evaluation", "protocol"):
        if isinstance(block.get(key), Mapping):
            return protocol_version(block[key])
    return int(block.get("version", 1))


def check_protocol_versions(named: Mapping[str, Any], *, what: str = "runs") -> int:
    """The one protocol version of several metrics (``{label: metrics}``).

    Raises
    ------
    ConfigError
        The metrics come from different protocol versions: their numbers are not comparable.
    """
    versions = {label: protocol_version(m) for label, m in named.items()}
    found = sorted(set(versions.values()))
    if len(found) > 1:
        by = "; ".join(f"version {v}: " + ", ".join(sorted(k for k, x in versions.items()
                                                            if x == v)) for v in found)
        raise ConfigError(f"these {what} were evaluated under different protocol versions "
                          f"({by}); their numbers are not comparable: rerun the older ones "
                          f"with `kkl-casadi evaluate RUN_DIR` (version {PROTOCOL_VERSION})")
    return found[0] if found else PROTOCOL_VERSION
