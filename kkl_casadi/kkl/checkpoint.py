"""Stage-2 checkpoints: metadata and :func:`load_observer`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from .. import storage as _io
from ..errors import CheckpointError
from ..options import LEGACY_VARIANTS, VARIANTS, canonical_variant, default_nz, legacy_name
from ..options.stage2 import ARCH_KEYS, poles_arg
from ..seeding import generator as seeded
from .model import KKLModel, KKLObserver, build_model

log = logging.getLogger(__name__)


CKPT_KIND = "kkl_observer"


def _variant_file(out, variant: str, pattern: str) -> Path:
    """``out/<pattern % variant>``; a run directory written before 0.2.0 holds the file under
    the variant's old spelling, which is then used (so that it resumes, evaluates, exports)."""
    new = Path(out) / (pattern % variant)
    old = Path(out) / (pattern % legacy_name(variant))
    return old if not new.exists() and old.exists() else new


def observer_path(out, variant: str) -> Path:
    """The checkpoint of ``variant`` in the stage-2 directory ``out``."""
    return _variant_file(out, variant, "observer_%s.pt")


def stage2_json_path(out, variant: str) -> Path:
    """The metrics file of ``variant`` in the stage-2 directory ``out``."""
    return _variant_file(out, variant, "stage2_%s.json")


def restarts_dir(out, variant: str) -> Path:
    """The folder of the restarts of ``variant`` in the stage-2 directory ``out``."""
    return _variant_file(out, variant, "restarts_%s")


def recorded_variant(meta: dict) -> str:
    """The variant a checkpoint's metadata records (older checkpoints: the 0.1 spelling)."""
    v = meta.get("variant")
    return LEGACY_VARIANTS.get(v, v)


def _meta_for(system, Q, R, variant, preset, seed, cfg, info_hash):
    arch = {k: cfg[k] for k in ARCH_KEYS}
    arch["nz"] = int(cfg["nz"] or default_nz(system.nx, system.ny))
    arch["latent"] = VARIANTS[variant]["latent"]
    meta = {"system": system.name, "fingerprint": system.fingerprint, "nx": system.nx,
            "ny": system.ny, "domain": [list(map(float, system.domain[0])),
                                        list(map(float, system.domain[1]))],
            "Q": Q.tolist(), "R": R.tolist(), "variant": variant,
            "name": variant, "l_opt": VARIANTS[variant]["l_opt"],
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
    cfg["poles"] = poles_arg(cfg["poles"])
    gen = generator or seeded(0)  # the weights are overwritten by the checkpoint's
    return build_model(meta["nx"], meta["ny"], meta["domain"], cfg, arch["latent"], gen,
                       input_domain=meta.get("input_domain"))


def load_observer(path, system=None, *, variant: str | None = None,
                  map_location: str | torch.device | None = None) -> KKLObserver:
    """Reload an observer saved by :func:`train_observer`.

    Parameters
    ----------
    path : path-like
        ``observer_<variant>.pt``, or the stage-2 directory together with ``variant``.
    system : SymbolicSystem, optional
        If given, the checkpoint must have been trained on it (fingerprint); it is attached to
        the observer (needed for Ψ̂_KKL).
    variant : str, optional
        With a directory ``path``: which ``observer_<variant>.pt`` to load.
    map_location : device, optional
        Where the observer lives (default: CPU).
    """
    p = Path(path)
    if variant is not None:
        variant = canonical_variant(variant)
    if p.is_dir():
        if variant is None:
            found = sorted(p.glob("observer_*.pt"))
            raise CheckpointError(f"{p} is a directory; pass variant= (found "
                                  f"{[f.name for f in found]})")
        p = observer_path(p, variant)
    expect = {"fingerprint": system.fingerprint} if system is not None else None
    meta, st = _io.load_checkpoint(p, CKPT_KIND, expect=expect,
                                   map_location=map_location or "cpu")
    if variant is not None and recorded_variant(meta) != variant:
        raise CheckpointError(f"{p} holds variant {recorded_variant(meta)!r}, not {variant!r}")
    if not meta.get("done", False):
        log.warning("%s is an unfinished training checkpoint", p)
    model = _model_from_meta(meta)
    try:
        model.load_state_dict(st["model"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{p}: weights do not fit the recorded architecture: {exc}") \
            from exc
    model.to(map_location or "cpu").eval()
    return KKLObserver(model, recorded_variant(meta), system=system, meta=meta)
