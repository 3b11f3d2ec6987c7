"""The options of the standard evaluation protocol (docs/design.md) as one value.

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

__all__ = ["DEFAULT_PROTOCOL", "Protocol"]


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

#: Defaults of the standard protocol, under the key names of the ``protocol`` block of
#: metrics.json (``conv_threshold`` is the field ``threshold``).
DEFAULT_PROTOCOL = {"dt": _DEFAULT.dt, "horizon": _DEFAULT.horizon, "n_traj": _DEFAULT.n_traj,
                    "t_window": _DEFAULT.t_window, "conv_threshold": _DEFAULT.threshold,
                    "div_bound": _DEFAULT.div_bound, "n_boot": _DEFAULT.n_boot,
                    "ci_level": _DEFAULT.ci_level}
