"""The training dtypes, by name (torch is imported only when a dtype is asked for)."""

from __future__ import annotations

from ..errors import ConfigError

#: the dtype names the options accept
DTYPES = ("float32", "float64")


def torch_dtype(name: str):
    """The ``torch.dtype`` of an option's dtype name (``"float32"`` or ``"float64"``)."""
    import torch

    if name not in DTYPES:
        raise ConfigError(f"dtype must be 'float32' or 'float64', got {name!r}")
    return getattr(torch, name)
