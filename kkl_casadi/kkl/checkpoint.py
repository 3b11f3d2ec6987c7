"""Stage-2 checkpoints: metadata and :func:`load_observer`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from .. import storage as _io
from ..errors import CheckpointError
from ..options import (LEGACY_VARIANTS, REGRESS, VARIANTS, canonical_variant, default_nz,
                       legacy_name)
from ..options.stage2 import ARCH_KEYS, poles_arg
from ..riccati.checkpoint import wrong_system_message
from ..seeding import generator as seeded
from .model import KKLModel, KKLObserver, build_model

log = logging.getLogger(__name__)


CKPT_KIND = "kkl_observer"
#: the checkpoint of ``kkl_regress`` in a stage-2 folder (kind ``"kkl_regress"``)
REGRESS_FILE = f"observer_{REGRESS}.pt"
REGRESS_KIND = "kkl_regress"


def checkpoint_kind(path) -> str:
    """The kind of the stage-2 checkpoint at ``path``, from its name: ``kkl_regress``'s or a
    stage-2 training's (:data:`CKPT_KIND`)."""
    return REGRESS_KIND if Path(path).name == REGRESS_FILE else CKPT_KIND


def _variant_file(out, variant: str, pattern: str) -> Path:
    """``out/<pattern % variant>``; a run directory written before 0.2.0 holds the file under
    the variant's old spelling, which is then used (so that it resumes, evaluates, exports)."""
    new = Path(out) / (pattern % variant)
    if variant not in LEGACY_VARIANTS.values():    # kkl_regress: no 0.1 spelling
        return new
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


def _variants_in(folder: Path) -> list[str]:
    """The variants whose checkpoint ``folder`` holds (0.1 spellings in their 0.2 names)."""
    names = [f.stem[len("observer_"):] for f in sorted(folder.glob("observer_*.pt"))]
    return [LEGACY_VARIANTS.get(n, n) for n in names]


def _stage2_of(folder: Path) -> Path | None:
    """``folder/stage2`` when ``folder`` is a run folder with observers in it."""
    sub = folder / "stage2"
    return sub if sub.is_dir() and _variants_in(sub) else None


def _folder_without_variant(p: Path) -> str:
    found = _variants_in(p)
    if found:
        return (f"{p} is a folder of observers ({', '.join(found)}); pass variant=, e.g. "
                f"load_observer({str(p)!r}, system, variant={found[0]!r}), or the file itself")
    sub = _stage2_of(p)
    if sub is not None:
        return (f"{p} holds no observer but looks like a run folder: pass {sub} and "
                f"variant= (one of {', '.join(_variants_in(sub))})")
    return (f"{p} holds no observer_<variant>.pt; check the path, or train one there: "
            f"kkl-casadi train-observer SYSTEM --info STAGE1 --out {p} (Python: "
            f"train_observer(system, info_inv, Q, R, out={str(p)!r}))")


def _missing_observer(p: Path, variant: str | None) -> str:
    """``no checkpoint file at …`` for stage 2, with where to look and how to make one."""
    folder = p.parent
    if variant is None and p.stem.startswith("observer_"):
        variant = p.stem[len("observer_"):]
    found = _variants_in(folder) if folder.is_dir() else []
    if variant == REGRESS:
        return (f"no checkpoint file at {p}; fit it there with kkl-casadi train-observer "
                f"SYSTEM --variant {REGRESS} --out {folder} (no stage 1), or rerun the "
                "`kkl-casadi run` of its run folder")
    if found:
        return (f"no checkpoint file at {p}; {folder} holds the variant(s) "
                f"{', '.join(found)}: pass one of them, or train {variant or 'this one'} "
                f"there: kkl-casadi train-observer SYSTEM --info STAGE1 --variant "
                f"{variant or 'VARIANT'} --out {folder}")
    sub = _stage2_of(folder)
    if sub is not None:
        return (f"no checkpoint file at {p}; {folder} looks like a run folder: pass "
                f"{sub / p.name}")
    where = "" if folder.is_dir() else f" ({folder} does not exist)"
    v = variant or "VARIANT"
    return (f"no checkpoint file at {p}{where}; check the path, or train the observer first: "
            f"kkl-casadi run SYSTEM (writes RUN/stage2/observer_<variant>.pt) or kkl-casadi "
            f"train-observer SYSTEM --info STAGE1 --variant {v} --out {folder} (Python: "
            f"train_observer(system, info_inv, Q, R, variant={v!r}, out={str(folder)!r}))")


def load_observer(path, system=None, *, variant: str | None = None,
                  map_location: str | torch.device | None = None):
    """Reload an observer saved by :func:`train_observer` (or, for ``kkl_regress``'s file
    or ``variant="kkl_regress"``, the :class:`~kkl_casadi.kkl.regress.RegressionKKL` of a run,
    on the CPU).

    Parameters
    ----------
    path : path-like
        ``observer_<variant>.pt``, or the stage-2 directory together with ``variant``.
    system : SymbolicSystem, optional
        If given, the checkpoint must have been trained on it (fingerprint; a mismatch names
        both systems and the call that loads the checkpoint); it is attached to the observer
        (needed for Ψ̂_KKL).
    variant : str, optional
        With a directory ``path``: which ``observer_<variant>.pt`` to load.
    map_location : device, optional
        Where the observer lives (default: CPU).
    """
    p = Path(path)
    if variant is not None:
        variant = canonical_variant(variant, learned=True)
    if p.is_dir() and variant is None:
        raise CheckpointError(_folder_without_variant(p))
    if variant is not None and (p.is_dir() or p.suffix != ".pt"):
        p = observer_path(p, variant)
    if not p.is_file():
        raise CheckpointError(_missing_observer(p, variant))
    if variant == REGRESS or _io.checkpoint_kind(p) == REGRESS_KIND:
        from .regress import load_regression_kkl
        return load_regression_kkl(p, system)
    meta, st = _io.load_checkpoint(p, CKPT_KIND, map_location=map_location or "cpu")
    if system is not None and meta.get("fingerprint") != system.fingerprint:
        raise CheckpointError(wrong_system_message(p, meta, system,
                                                   "load_observer(path, {system})"))
    if variant is not None and recorded_variant(meta) != variant:
        raise CheckpointError(f"{p} holds variant {recorded_variant(meta)!r}, not {variant!r}; "
                              f"pass variant={recorded_variant(meta)!r} or the file of "
                              f"{variant!r}")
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
