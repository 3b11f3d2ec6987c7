"""Small validators shared by the option tables."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import ConfigError


def preset_with(presets: Mapping[str, dict], preset: str, options: Mapping[str, Any] | None,
                what: str) -> dict:
    """A copy of ``presets[preset]`` updated by ``options``; an unknown preset or option (of
    ``what``, e.g. ``"stage-2 option"``) is a :class:`ConfigError`."""
    if preset not in presets:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(presets)}")
    cfg = copy.deepcopy(presets[preset])
    for k, v in (options or {}).items():
        if k not in cfg:
            raise ConfigError(f"unknown {what} {k!r}; known: {sorted(cfg)}")
        cfg[k] = v
    return cfg


def check_integers(cfg: dict, keys, low: int | Mapping[str, int] = 1) -> None:
    """Each ``cfg[k]`` an integer (not a bool) at least ``low`` (or ``low[k]``, default 1)."""
    for k in keys:
        least = low.get(k, 1) if isinstance(low, Mapping) else low
        v = cfg[k]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
            raise ConfigError(f"{k} must be an integer >= {least}, got {v!r}")
