"""Stage-1 checkpoint: names on disk, :func:`load_info_inv`, and the messages of the loaders.
"""

from __future__ import annotations

import json
import re
import shlex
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


def _as_recorded(value: Any) -> Any:
    """``value`` as a checkpoint's JSON metadata records it (arrays and tensors as lists)."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist()))


def _short(value: Any, n: int = 60) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= n else text[:n - 1] + "…"


def catalogue_call(name: str, fingerprint: str) -> str | None:
    """``systems.get_system('name')`` when the catalogue's ``name`` is the model of
    ``fingerprint`` (so a message can give the exact call), else None."""
    from ..systems import CATALOGUE

    if name not in CATALOGUE:
        return None
    try:
        same = CATALOGUE[name]().fingerprint == fingerprint
    except Exception:  # a message must not fail on the catalogue
        return None
    return f"systems.get_system({name!r})" if same else None


def wrong_system_message(path, meta: Mapping[str, Any], system, call: str) -> str:
    """One line for a checkpoint ``path`` (metadata ``meta``) loaded with another ``system``:
    the two systems and the call that loads it, ``call`` with ``{system}`` for the system
    argument (e.g. ``"load_observer(path, {system})"``)."""
    trained = meta.get("system", "?")
    given = getattr(system, "name", "?")
    fp = str(meta.get("fingerprint", ""))
    exact = catalogue_call(trained, fp)
    arg = exact or f"the SymbolicSystem {trained!r} it was trained on"
    if trained != given:
        return (f"{path} was trained for system {trained!r}, not {given!r}; pass the system "
                f"it was trained for ({call.format(system=arg)})")
    return (f"{path} was trained for another model of system {trained!r} (its f, h, state "
            f"names or domain differ from the {given!r} given: fingerprint {fp[:12]} vs "
            f"{str(system.fingerprint)[:12]}); pass the system exactly as it was trained "
            f"({call.format(system=arg)}), or retrain on this one")


def missing_info_inv_message(p: Path) -> str:
    """``no checkpoint file at …`` for stage 1, with where to look and how to make one."""
    folder = p.parent if p.suffix == ".pt" else p   # a folder that does not exist
    for sub in ("stage1", "compare_R/stage1"):
        if (folder / sub / CHECKPOINT_NAME).is_file():
            return (f"no checkpoint file at {p}; {folder} looks like a run folder: pass "
                    f"{folder / sub} (its stage-1 folder)")
    where = ("" if folder.is_dir() else " (no such folder)" if folder == p
             else f" ({folder} does not exist)")
    return (f"no checkpoint file at {p}{where}; check the path (a stage-1 folder holds "
            f"{CHECKPOINT_NAME}), or train stage 1 there first: kkl-casadi train-info SYSTEM "
            f"--out {_shell(str(folder))} (Python: train_info_inv(system, Q, R, "
            f"out={str(folder)!r}))")


def _shell(text: str) -> str:
    """``text`` as one shell word (quoted when it holds blanks, brackets, quotes...)."""
    return text if re.fullmatch(r"[\w@%+=:,./-]+", text) else shlex.quote(text)


def load_info_inv(path: str | Path, *, system=None, expect: Mapping[str, Any] | None = None,
                  map_location: str | torch.device | None = None) -> InfoInvNet:
    """Load a trained ``P̂⁻¹`` written by :func:`train_info_inv`.

    Parameters
    ----------
    path : path
        The output directory (``info_inv.pt`` inside it) or the checkpoint file itself.
    system : SymbolicSystem, optional
        If given, the checkpoint must have been trained on it (its fingerprint); a mismatch
        names both systems and the call that loads the checkpoint.
    expect : mapping, optional
        Metadata that must match (e.g. ``{"fingerprint": system.fingerprint}``, ``{"R":
        R}``); a mismatch names the recorded and the expected value.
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
        Missing file, another kind of checkpoint, a foreign/corrupt file, another system or a
        mismatched ``expect``; each message says what to pass or run instead.
    """
    p = Path(path)
    if p.is_dir():
        p = p / CHECKPOINT_NAME
    if not p.is_file():
        raise CheckpointError(missing_info_inv_message(p))
    meta, state = load_checkpoint(p, KIND)
    _check_expected(p, meta, system, expect)
    try:
        with no_global_rng():  # the weights are overwritten: the user's RNG stays as it was
            net = InfoInvNet(**meta["architecture"])
        net.load_state_dict({k: v.to(torch.float64) for k, v in state["model"].items()})
        net.restore_buffers()  # in float64, as the network train_info_inv returns
    except (KeyError, TypeError, RuntimeError, ConfigError, DataError) as exc:
        raise CheckpointError(f"{p} is an info_inv checkpoint but cannot be rebuilt: {exc}") \
            from exc
    net.eval()
    net.meta = meta
    return net.to(map_location) if map_location is not None else net


def _check_expected(p: Path, meta: dict, system, expect) -> None:
    call = "load_info_inv(path, system={system})"
    if system is not None and meta.get("fingerprint") != system.fingerprint:
        raise CheckpointError(wrong_system_message(p, meta, system, call))
    for key, want in (expect or {}).items():
        want, have = _as_recorded(want), meta.get(key)
        if want == have:
            continue
        if key == "fingerprint":
            exact = catalogue_call(meta.get("system", "?"), str(have))
            hint = (f"; pass expect={{'fingerprint': {exact}.fingerprint}}" if exact else
                    "; pass the fingerprint of the system it was trained on")
            raise CheckpointError(
                f"{p} was trained for system {meta.get('system', '?')!r} (fingerprint "
                f"{str(have)[:12]}), not for the system of fingerprint {str(want)[:12]} that "
                f"expect= asks for{hint}, or train stage 1 for that system: kkl-casadi "
                f"train-info SYSTEM --out FOLDER (Python: train_info_inv(system, Q, R, "
                f"out=FOLDER))")
        option = (f" --{key} {_shell(json.dumps(want))}" if key in ("Q", "R", "seed")
                  else "")
        raise CheckpointError(
            f"{p} was trained with {key}={_short(have)}, but expect= asks for "
            f"{key}={_short(want)}; load a stage-1 checkpoint trained with {key}="
            f"{_short(want)}, or train one: kkl-casadi train-info SYSTEM{option} --out FOLDER "
            f"(Python: train_info_inv(system, Q, R, ..., out=FOLDER))")
