"""Stage-2 checkpoints: metadata and :func:`load_observer`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from .. import storage as _io
from ..errors import CheckpointError
from ..seeding import generator as seeded
from .model import KKLModel, KKLObserver, build_model
from .presets import _ARCH_KEYS, VARIANTS, _poles_arg, default_nz

log = logging.getLogger(__name__)


CKPT_KIND = "kkl_observer"


def _meta_for(system, Q, R, variant, preset, seed, cfg, info_hash):
    arch = {k: cfg[k] for k in _ARCH_KEYS}
    arch["nz"] = int(cfg["nz"] or default_nz(system.nx, system.ny))
    arch["latent"] = VARIANTS[variant]["latent"]
    meta = {"system": system.name, "fingerprint": system.fingerprint, "nx": system.nx,
            "ny": system.ny, "domain": [list(map(float, system.domain[0])),
                                        list(map(float, system.domain[1]))],
            "Q": Q.tolist(), "R": R.tolist(), "variant": variant,
            "name": VARIANTS[variant]["name"], "l_opt": VARIANTS[variant]["l_opt"],
            "preset": preset, "seed": int(seed), "config": cfg, "architecture": arch,
            "info_inv_hash": info_hash}
    if getattr(system, "nu", 0):
        meta["nu"] = int(system.nu)
        meta["input_domain"] = [list(map(float, system.input_domain[0])),
                                list(map(float, system.input_domain[1]))]
    return meta


def _model_from_meta(meta: dict, generator=None) -> KKLModel:
    arch = dict(meta["architecture"])
    cfg = dict(meta["config"], nz=arch["nz"])
    cfg["poles"] = _poles_arg(cfg["poles"])
    gen = generator or seeded(0)  # the weights are overwritten by the checkpoint's
    return build_model(meta["nx"], meta["ny"], meta["domain"], cfg, arch["latent"], gen,
                       input_domain=meta.get("input_domain"))


def load_observer(path, system=None, *, variant: str | None = None,
                  map_location: str | torch.device | None = None) -> KKLObserver:
    """Reload an observer saved by :func:`train_observer`.

    Parameters
    ----------
    path : path-like
        ``observer_<variant>.pt``, or the output directory together with ``variant``.
    system : SymbolicSystem, optional
        If given, the checkpoint must have been trained on it (fingerprint); it is attached to
        the observer (needed for Ψ̂_KKL).
    variant : str, optional
        With a directory ``path``: which ``observer_<variant>.pt`` to load.
    map_location : device, optional
        Where the observer lives (default: CPU).
    """
    p = Path(path)
    if p.is_dir():
        if variant is None:
            found = sorted(p.glob("observer_*.pt"))
            raise CheckpointError(f"{p} is a directory; pass variant= (found "
                                  f"{[f.name for f in found]})")
        p = p / f"observer_{variant}.pt"
    expect = {"fingerprint": system.fingerprint} if system is not None else None
    meta, st = _io.load_checkpoint(p, CKPT_KIND, expect=expect,
                                   map_location=map_location or "cpu")
    if variant is not None and meta.get("variant") != variant:
        raise CheckpointError(f"{p} holds variant {meta.get('variant')!r}, not {variant!r}")
    if not meta.get("done", False):
        log.warning("%s is an unfinished training checkpoint", p)
    model = _model_from_meta(meta)
    try:
        model.load_state_dict(st["model"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{p}: weights do not fit the recorded architecture: {exc}") \
            from exc
    model.to(map_location or "cpu").eval()
    return KKLObserver(model, meta["name"], system=system, meta=meta)
