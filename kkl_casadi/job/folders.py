"""The output folders of the commands, checked before anything is written.

:func:`check_run_dir` compares a run folder's ``run.json`` and every checkpoint in it with the
run about to start; :func:`check_run_folder` does the same for ``evaluate`` and ``export``;
:func:`check_stage_folder` for the folders of ``train-info`` and ``train-observer``. Every
refusal names what the folder holds, what was asked, the option that sets it and the command
that resumes or repairs it.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, ConfigError
from ..storage import check_output_dir, checkpoint_meta
from ..weights import same_weight

log = logging.getLogger(__name__)

__all__ = ["check_run_dir", "check_run_folder", "check_stage_folder", "checkpoint_files",
           "comparison_weight", "read_run_json"]


def comparison_weight(R: np.ndarray) -> np.ndarray:
    """The weight the paper compares with (§6.3): R = 1 ↔ R = 10⁻²."""
    return R * 1e-2 if np.allclose(R, np.eye(len(R))) else np.eye(len(R))



#: run.json entries and how the command line sets them
_OPTION = {"system": "SYSTEM", "fingerprint": "SYSTEM", "preset": "--preset", "seed": "--seed",
           "Q": "--Q", "R": "--R", "compare_R": "--no-compare-R", "input": "--input"}
#: the entries a checkpoint records too (the others only change the evaluation)
_TRAINED = ("fingerprint", "preset", "seed", "Q", "R")


def _num(v) -> str:
    """A number as short as it reads back exactly (``1``, ``0.01``, ``0.123456789``)."""
    v = float(v)
    return f"{v:g}" if float(f"{v:g}") == v else repr(v)


def _weight_arg(w) -> str:
    """A recorded weight as ``--R`` takes it: a number for a multiple of I, else JSON."""
    a = np.asarray(w, float)
    if a.ndim == 2 and np.array_equal(a, a[0, 0] * np.eye(len(a))):
        return _num(a[0, 0])
    return "'" + json.dumps(a.tolist()) + "'"


def _input_arg(desc) -> str | None:
    if not isinstance(desc, dict):
        return None
    if desc.get("kind") == "constant":
        return "constant:" + ",".join(_num(v) for v in desc["value"])
    if desc.get("kind") == "multisine" and len(set(desc.get("amps") or [1])) == 1:
        return ("multisine:" + ",".join(_num(v) for v in desc["freqs"])
                + f"@{_num(desc['fill'])}")
    return None


def _value(key, v) -> str:
    if key == "input":
        return _input_arg(v) or json.dumps(v)
    return json.dumps(v) if key in ("Q", "R") else str(v)


def _part(key, v) -> str:
    """``R = [[1.0]]``, or for the comparison what the command line says."""
    if key == "compare_R":
        return "the weight comparison (compare_R/)" if v else "--no-compare-R"
    return f"{key} = {_value(key, v)}"


def _rerun_hint(diffs) -> str:
    """``rerun with --seed 3 --R 1`` (the options that resume the recorded run), or ''."""
    add, drop = [], []
    for key, have, _ in diffs:
        if key in ("Q", "R"):
            add.append(f"--{key} {_weight_arg(have)}")
        elif key in ("seed", "preset"):
            add.append(f"--{key} {have}")
        elif key == "compare_R":
            (drop if have else add).append("--no-compare-R")
        elif key == "input" and _input_arg(have):
            add.append(f"--input {_input_arg(have)}")
        else:
            return ""  # the system: no option of this command resumes it
    words = ([f"with {' '.join(add)}"] if add else []) + \
        ([f"without {' '.join(drop)}"] if drop else [])
    return "rerun " + " and ".join(words) if words else ""


def _mismatch(diffs, typed=frozenset()) -> str:
    """``for R = [[1.0]], not [[0.5]] (--R)``: what a folder holds against what was asked,
    each ``(key, held, asked)`` of ``diffs``, and the options that set them."""
    hows = []
    for key, _, _ in diffs:
        if key == "compare_R":
            continue  # named by its part
        if key in ("Q", "R") and key not in typed:
            hows.append(f"the plant's default {key}; --{key} sets another")
        else:
            hows.append(_OPTION.get(key, key))
    held = " and ".join(_part(k, h) for k, h, _ in diffs)
    if len(diffs) == 1 and diffs[0][0] != "compare_R":
        asked = _value(diffs[0][0], diffs[0][2])
    else:
        asked = " and ".join(_part(k, w) for k, _, w in diffs)
    how = f" ({', '.join(dict.fromkeys(hows))})" if hows else ""
    return f"for {held}, not {asked}{how}"


def _differs(key, have, want) -> bool:
    if key in ("Q", "R"):
        return not same_weight(have, np.asarray(want, float))
    if key == "preset" and isinstance(have, dict):
        have = have.get("name")
    if key == "preset" and isinstance(want, dict):
        want = want.get("name")
    return have != want


def read_run_json(out: Path) -> dict | None:
    """``out/run.json``, None if absent; an unreadable one is a CheckpointError."""
    p = out / "run.json"
    if not p.is_file():
        return None
    try:
        old = json.loads(p.read_text())
        if not isinstance(old, dict):
            raise ValueError("not a JSON object")
        return old
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{p} is unreadable ({exc}); choose another --out or delete "
                              "that directory") from exc


def checkpoint_files(out: Path) -> list[tuple[Path, str, str]]:
    """The checkpoints of a run folder: ``(path, kind, branch)``, branch ``"R"`` for the run's
    own weight and ``"compare_R"`` for the comparison weight; restarts last."""
    from ..kkl.checkpoint import CKPT_KIND, checkpoint_kind
    from ..riccati.checkpoint import CHECKPOINT_NAME, KIND
    found = []
    for branch, base in (("R", out), ("compare_R", out / "compare_R")):
        if (base / "stage1" / CHECKPOINT_NAME).is_file():
            found.append((base / "stage1" / CHECKPOINT_NAME, KIND, branch))
        found += [(p, checkpoint_kind(p), branch)
                  for p in sorted((base / "stage2").glob("observer_*.pt")) if p.is_file()]
    for branch, base in (("R", out), ("compare_R", out / "compare_R")):
        found += [(p, CKPT_KIND, branch + "/restart")
                  for p in sorted((base / "stage2").glob("restarts_*/r*/observer_*.pt"))
                  if p.is_file()]
    return found


def _checkpoint_disagreement(out: Path, files, record: dict):
    """The first checkpoint of ``files`` made for another system, preset, seed, Q or R than
    ``record`` (the comparison weight for those under compare_R/): ``(file, key, have, want)``
    with the values as ``record`` writes them, or None."""
    for path, kind, branch in files:
        meta = checkpoint_meta(path, kind)
        for key in _TRAINED:
            if key not in record or (key == "seed" and branch.endswith("/restart")):
                continue  # a restart trains from its own seed (restart_seed)
            want = record[key]
            if key == "R" and branch.startswith("compare_R"):
                want = comparison_weight(np.asarray(want, float)).tolist()
            have = meta.get(key)
            if key == "preset" and isinstance(have, dict):
                have = have.get("name")
            if have is None:
                continue  # not recorded (an older checkpoint): its own loader decides
            if _differs(key, have, want):
                if key == "fingerprint" and "system_name" in record and \
                        meta.get("system") != record["system_name"]:
                    return path, "system", meta.get("system"), record["system_name"]
                return path, key, have, want
    return None


def _rel(path: Path, out: Path) -> str:
    try:
        return str(path.relative_to(out))
    except ValueError:
        return str(path)


def check_run_dir(out, record: dict, typed=frozenset(), default_input=None) -> None:
    """Refuse a run into a folder made for another system, preset, seed, Q, R, comparison or
    input signal: its ``run.json`` and every checkpoint in it are compared with ``record``
    (the run.json this run would write) before anything is written, and the refusal names
    both values and the option that sets them.  A ``run.json`` that disagrees with
    checkpoints that all match this run (one overwritten by an earlier, unfinished command) is
    replaced.  (A run that fails before its first checkpoint takes its run.json back,
    :func:`_started`; one left by a killed run is refused with how to start afresh.)"""
    out = Path(out)
    files = checkpoint_files(out)
    old = read_run_json(out)
    if old is not None:
        diffs = _run_json_diff(old, record, default_input)
        if diffs:
            if not files:  # left by a run killed before training, or by kkl-casadi 0.2.0
                raise CheckpointError(_refusal(out, diffs, typed, name=record["system_name"],
                                               stopped=True))
            if all(k in _TRAINED for k, _, _ in diffs) and \
                    _checkpoint_disagreement(out, files, record) is None:
                log.warning("%s/run.json records %s, but every checkpoint there was made for "
                            "this run: run.json is replaced", out,
                            " and ".join(_part(k, h) for k, h, _ in diffs))
                return
            raise CheckpointError(_refusal(out, diffs, typed, name=record["system_name"]))
    bad = _checkpoint_disagreement(out, files, record)
    if bad is not None:
        path, key, have, want = bad
        if key == "R" and path.is_relative_to(out / "compare_R"):
            raise CheckpointError(
                f"{out} holds {_rel(path, out)} trained with the comparison weight R = "
                f"{_value(key, have)}, not {_value(key, want)} (the comparison weight of R = "
                f"{_value(key, record['R'])}, --R); delete {out / 'compare_R'} to train the "
                "comparison anew, or choose another --out or delete that directory")
        raise CheckpointError(_refusal(out, [(key, have, want)], typed,
                                       what=f"checkpoints ({_rel(path, out)}) made",
                                       name=record.get("system_name")))


def _run_json_diff(old: dict, record: dict, default_input=None) -> list:
    """The entries of run.json ``old`` that differ from ``record``: ``[(key, old value, new
    value), ...]``; another system is the one entry ``("system", old name, new name)``, and
    another model of the same system ``("fingerprint", old, new)``."""
    diffs = []
    for key in ("fingerprint", "preset", "seed", "Q", "R", "compare_R", "input"):
        have, want = old.get(key), record.get(key)
        if key == "compare_R" and have is None:
            have = True                      # older run.json: the comparison was always made
        if key == "input" and have is None and "input" not in old:
            have = default_input             # older run.json: the system's default signal
        if not _differs(key, have, want):
            continue
        if key == "fingerprint":
            if old.get("system_name") != record["system_name"]:
                return [("system", old.get("system_name"), record["system_name"])]
            return [(key, have, want)]
        diffs.append((key, have, want))
    return diffs


def _refusal(out, diffs, typed, what="a run made", name=None, stopped=False) -> str:
    """The one line that refuses ``out``: what it holds against what was asked, and what to
    do (``stopped``: a run.json with no checkpoint, of a run that stopped before training)."""
    key, have, want = diffs[0]
    if key == "fingerprint":
        held = (f"for another model of {name or 'the system'} (fingerprint {have}, not {want}: "
                "its f, h, domain or options changed since)")
        hint = ""
    else:
        held, hint = _mismatch(diffs, typed), _rerun_hint(diffs)
    if stopped:
        todo = (f"it holds no checkpoint (that run stopped before training): delete "
                f"{out / 'run.json'} to start afresh, or choose another --out")
    else:
        todo = (f"{hint} to resume it, or " if hint else "") + \
            "choose another --out or delete that directory"
    return f"{out} holds {what} {held}; {todo}"


def check_run_folder(out, cfg: dict) -> None:
    """Refuse a run folder whose checkpoints do not match its ``run.json`` (``cfg``): a folder
    that mixes two runs (e.g. a run.json overwritten by a refused rerun) would evaluate or
    export models under another run's labels.  The refusal names both sides."""
    out = Path(out)
    record = {k: cfg[k] for k in _TRAINED + ("system_name",) if cfg.get(k) is not None}
    bad = _checkpoint_disagreement(out, checkpoint_files(out), record)
    if bad is None:
        return
    path, key, have, want = bad
    rel = _rel(path, out)
    if key == "system":
        raise CheckpointError(
            f"{out} mixes two runs: {rel} was trained for system {have!r}, but its run.json "
            f"records {want!r}; delete that directory and run again")
    if key == "fingerprint":
        raise CheckpointError(
            f"{out} mixes two runs: {rel} was trained for another model of "
            f"{cfg.get('system_name')} (fingerprint {have}) than its run.json records "
            f"({want}); delete that directory and run again")
    if key == "R" and path.is_relative_to(out / "compare_R"):
        raise CheckpointError(
            f"{out} mixes two runs: {rel} was trained with R = {_value(key, have)}, but the "
            f"comparison weight of its run.json's R = {_value('R', cfg.get('R'))} is "
            f"{_value(key, want)}; delete {out / 'compare_R'} and run again to train the "
            "comparison anew, or delete that directory")
    fix = ""
    if cfg.get("system"):  # the command that made the checkpoints resumes them, run.json too
        opts = {"preset": cfg.get("preset"), "seed": cfg.get("seed"), key: have}
        words = [f"--{k} {_weight_arg(v) if k in ('Q', 'R') else v}"
                 for k, v in opts.items() if v is not None]
        if key != "Q" and cfg.get("Q") is not None:
            words.append(f"--Q {_weight_arg(cfg['Q'])}")
        if key != "R" and cfg.get("R") is not None:
            words.append(f"--R {_weight_arg(cfg['R'])}")
        if cfg.get("compare_R") is False:
            words.append("--no-compare-R")
        fix = (f"`kkl-casadi run {cfg['system']} {' '.join(words)} --out {out}` resumes "
               "those checkpoints and writes the run.json that matches them, or ")
    raise CheckpointError(
        f"{out} mixes two runs: {rel} was trained with {key} = {_value(key, have)}, but its "
        f"run.json records {key} = {_value(key, want)}; {fix}delete that directory")


def check_stage_folder(out, stage: str, system, Q: np.ndarray, R: np.ndarray, preset, seed,
                       *, typed=frozenset(), variant: str | None = None, info=None,
                       info_arg=None) -> None:
    """Refuse, before anything is written, the output folder of ``kkl-casadi train-info``
    (``stage="stage1"``: ``info_inv.pt``) or ``train-observer`` (``"stage2"``:
    ``observer_*.pt``) when it cannot be written, is a run folder (run.json), or holds a
    checkpoint made for another system, preset, seed, Q or R — for ``variant``'s own file
    also on another stage-1 result than ``info`` (``--info info_arg``).  ``Q``, ``R`` are the
    resolved weights; ``typed`` the ones given on the command line."""
    from ..kkl.checkpoint import CKPT_KIND, checkpoint_kind, observer_path
    from ..kkl.run import state_hash
    from ..riccati.checkpoint import CHECKPOINT_NAME, KIND
    out = Path(out)
    check_output_dir(out)
    command = "train-info" if stage == "stage1" else "train-observer"
    if (out / "run.json").is_file():
        raise ConfigError(f"{out} is the folder of a `kkl-casadi run` (it holds run.json); "
                          f"give {command} its own --out")
    if stage == "stage1":
        files = [(out / CHECKPOINT_NAME, KIND, "R")] if (out / CHECKPOINT_NAME).is_file() \
            else []
        label = "a stage-1 result"
    else:
        files = [(p, checkpoint_kind(p), "R") for p in sorted(out.glob("observer_*.pt"))
                 if p.is_file()]
        files += [(p, CKPT_KIND, "R/restart")
                  for p in sorted(out.glob("restarts_*/r*/observer_*.pt")) if p.is_file()]
        label = "an observer"
    record = {"fingerprint": system.fingerprint, "system_name": system.name,
              "preset": preset if isinstance(preset, str) else None, "seed": int(seed),
              "Q": np.asarray(Q).tolist(), "R": np.asarray(R).tolist()}
    record = {k: v for k, v in record.items() if v is not None}
    bad = _checkpoint_disagreement(out, files, record)
    if bad is not None:
        path, key, have, want = bad
        raise CheckpointError(_refusal(out, [(key, have, want)], typed,
                                       what=f"{label} ({_rel(path, out)}) made",
                                       name=system.name))
    if stage == "stage2" and variant is not None and info is not None:
        own = observer_path(out, variant)
        if own.is_file():
            have = checkpoint_meta(own, CKPT_KIND).get("info_inv_hash")
            if have is not None and have != state_hash(info):
                raise CheckpointError(
                    f"{out} holds {_rel(own, out)} trained on another stage-1 result than "
                    f"--info {info_arg}; give the --info it was trained on to resume it, or "
                    "choose another --out or delete that file")


