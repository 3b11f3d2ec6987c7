"""Stage-1 checkpoint: names on disk and :func:`load_info_inv`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ..errors import CheckpointError, ConfigError, DataError
from ..seeding import no_global_rng
from ..storage import load_checkpoint
from .network import InfoInvNet


KIND = "info_inv"
CHECKPOINT_NAME = "info_inv.pt"
METRICS_NAME = "stage1.json"


def load_info_inv(path: str | Path, *, expect: Mapping[str, Any] | None = None,
                  map_location: str | torch.device | None = None) -> InfoInvNet:
    """Load a trained ``P̂⁻¹`` written by :func:`train_info`.

    Parameters
    ----------
    path : path
        The output directory (``info_inv.pt`` inside it) or the checkpoint file itself.
    expect : mapping, optional
        Metadata that must match (e.g. ``{"fingerprint": system.fingerprint}``).
    map_location : device, optional
        Where the returned network lives (default: CPU).

    Returns
    -------
    InfoInvNet
        float64, eval mode; ``x (..., nx) -> P̂⁻¹(x) (..., nx, nx)`` (for a system with known
        inputs the joint point ``(x, u) (..., nx + nu)``); ``.meta`` holds the checkpoint
        metadata (system, fingerprint, Q, R, preset, seed; ``nu``, ``input_domain``).

    Raises
    ------
    CheckpointError
        Missing file, another kind of checkpoint, a foreign/corrupt file, mismatched ``expect``.
    """
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    meta, state = load_checkpoint(p, KIND, expect=expect)
    try:
        with no_global_rng():  # the weights are overwritten: the user's RNG stays as it was
            net = InfoInvNet(**meta["architecture"])
        net.load_state_dict({k: v.to(torch.float64) for k, v in state["model"].items()})
        net.restore_buffers()  # in float64, as the network train_info returns
    except (KeyError, TypeError, RuntimeError, ConfigError, DataError) as exc:
        raise CheckpointError(f"{p} is an info_inv checkpoint but cannot be rebuilt: {exc}") \
            from exc
    net.eval()
    net.meta = meta
    return net.to(map_location) if map_location is not None else net
