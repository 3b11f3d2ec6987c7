"""Seeds: every random draw of the toolkit comes from a ``torch.Generator`` made here.

Training and evaluation never touch torch's global RNG (a user's ``torch.manual_seed`` state is
the same before and after a call).  A stream is named by the user's seed and a derivation
``seed · mult + offset`` (the formulas of the published runs); the result is reduced modulo
2⁶⁴, the range of :meth:`torch.Generator.manual_seed`, so seeds of any size work.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from .errors import ConfigError

__all__ = ["check_seed", "generator", "no_global_rng"]

_MOD = 2 ** 64


def check_seed(seed) -> int:
    """``seed`` as a Python int; refuse anything that is not a non-negative integer."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def generator(seed: int, *, mult: int = 1, offset: int = 0) -> torch.Generator:
    """A CPU generator seeded with ``(seed · mult + offset) mod 2⁶⁴``."""
    return torch.Generator().manual_seed((int(seed) * int(mult) + int(offset)) % _MOD)


@contextlib.contextmanager
def no_global_rng():
    """Run a block (e.g. building a module whose weights are then overwritten) without
    advancing torch's global CPU RNG."""
    with torch.random.fork_rng(devices=[]):
        yield
