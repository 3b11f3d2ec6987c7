"""The one device resolution of the toolkit: every entry point (``train_info``,
``train_observer``, ``evaluate_observers``, ``run``, ``evaluate`` and so every CLI subcommand)
turns its ``device`` argument into a ``torch.device`` here, so an unusable device is refused
before any work or any file is written."""

from __future__ import annotations

import contextlib

import torch

from .errors import ConfigError

__all__ = ["resolve_device", "torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int):
    """Run the block with ``n`` torch CPU threads, then restore the previous count.

    The count changes the order of floating-point reductions, so a training's result depends
    on it; the pipeline trains with a fixed count for numbers that do not depend on the
    machine's cores or on ``--jobs`` (docs/design.md, reproducibility).
    """
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def resolve_device(device) -> torch.device:
    """``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"`` or a ``torch.device``) checked.

    Raises
    ------
    ConfigError
        Not a device name, a kind other than CPU / CUDA, or CUDA without a CUDA device.
    """
    if isinstance(device, torch.device):
        dev = device
    elif isinstance(device, str):
        try:
            dev = torch.device(device)
        except RuntimeError:
            raise ConfigError(f"device must be 'cpu' or 'cuda' (optionally 'cuda:N'), got "
                              f"{device!r}") from None
    else:
        raise ConfigError(f"device must be a string like 'cpu' or 'cuda', got {device!r}")
    if dev.type not in ("cpu", "cuda"):
        raise ConfigError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {device!r} was asked but no CUDA device is available; "
                              "use device='cpu' (--device cpu)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ConfigError(f"device {device!r}: only {torch.cuda.device_count()} CUDA "
                              "device(s) here")
    return dev
