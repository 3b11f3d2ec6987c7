"""``kkl-casadi export``: a run folder's observer written out for use without torch
(:func:`export_run`), with the files of :mod:`kkl_casadi.torch_to_casadi.files`."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import casadi as ca
import numpy as np

from .._version import __version__
from ..errors import CheckpointError, ConfigError, KKLError
from ..evaluation.metrics import DEFAULT_PROTOCOL
from ..evaluation.protocol import PROTOCOL_VERSION
from ..kkl import load_observer
from ..kkl.checkpoint import observer_path
from ..options import canonical_variant
from ..riccati import load_info_inv
from ..storage import atomic_write_json, removed_if_left_empty
from ..systems import get_system
from ..torch_to_casadi import to_casadi
from ..torch_to_casadi.errors import CompilerNotFoundError, DeployError
from ..torch_to_casadi.files import (BUILD_CMD, C_BASENAME, FORMAT, FUNCTION_PREFIX, build_c,
                                     check_writable, save_function, signature, write_c_sources)

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_VARIANT", "chosen_variant", "export_run"]

#: observer.json["usage"]: the causal scheme of the evaluation (docs/design.md, "Sample
#: alignment"), one estimate per sample: the step to t_k is taken once y_k has arrived.
_USAGE = ("z = T(xhat0); xhat_0 = tau(z); then for each later sample k = 1, 2, ...: "
          "z = step(z, y_{k-1}, y_k, dt); xhat_k = tau(z)  (N samples give N estimates; "
          "y linear between the two samples over the step)")
_USAGE_U = ("z = T(xhat0); xhat_0 = tau(z); then for each later sample k = 1, 2, ...: "
            "z = step(z, y_{k-1}, y_k, u_{k-1}, dt); xhat_k = tau(z)  (N samples give N "
            "estimates; y linear between the two samples, u_{k-1} held over [t_{k-1}, t_k])")
_ALIGNMENT = ("y_k at t_k = k dt; the estimate at t_k uses y_0..y_k (and u_0..u_{k-1}); "
              "xhat_0 = tau(T(xhat0))")


def _run_config(run_dir: Path) -> dict:
    p = run_dir / "run.json"
    if not run_dir.is_dir() or not p.is_file():
        raise CheckpointError(f"{run_dir} holds no run.json: give the output folder of "
                              "`kkl-casadi run`")
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{p} is not readable JSON: {exc}") from exc


def _protocol_dt(run_dir: Path) -> float:
    """The step of the run's evaluation (metrics.json), else the protocol default."""
    try:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        return float(metrics["evaluation"]["protocol"]["dt"])
    except (OSError, ValueError, KeyError, TypeError):
        return float(DEFAULT_PROTOCOL["dt"])


#: what :func:`export_run` exports without ``variant`` where the run has not chosen yet
DEFAULT_VARIANT = "kkl_opt_latent"


def chosen_variant(run_dir) -> str:
    """The observer a run chose to deploy: ``metrics.json["evaluation"]["selection"]
    ["chosen"]`` (the lowest Test-M RMSE on its validation trajectories), or
    :data:`DEFAULT_VARIANT` where the run has no evaluation yet."""
    try:
        metrics = json.loads((Path(run_dir) / "metrics.json").read_text())
        chosen = metrics["evaluation"]["selection"]["chosen"]
    except (OSError, ValueError, KeyError, TypeError):
        chosen = None
    if not isinstance(chosen, str):
        log.warning("%s records no observer chosen on validation trajectories (no evaluation "
                    "yet, or one before 0.2): exporting %s; give --variant to choose",
                    run_dir, DEFAULT_VARIANT)
        return DEFAULT_VARIANT
    return chosen


def export_run(run_dir, *, variant: str | None = None, out=None, c: bool = False,
               system=None) -> dict:
    """Export the observer of a ``kkl-casadi run`` folder for use without torch.

    Parameters
    ----------
    run_dir : path-like
        The output folder of :func:`kkl_casadi.run` (``run.json``, ``stage1/``, ``stage2/``).
    variant : str, optional
        ``kkl_opt``, ``kkl_opt_latent``, ``kkl_contract``, ``kkl_heuristic`` or
        ``kkl_regress`` (the 0.1 spellings ``opt``, … warn and work); default the one the run
        chose on its validation trajectories (:func:`chosen_variant`).
    out : path-like, optional
        Output folder, default ``RUN_DIR/export/<variant>``.
    c : bool
        Also write C sources + header (CasADi's code generator) and ``main.c``, and build
        ``main`` with the system C compiler.
    system : SymbolicSystem, optional
        Needed only when the run was made from a SymbolicSystem object (run.json records no
        system spec).

    Returns
    -------
    dict
        The metadata written to ``observer.json`` plus ``out`` (the folder), ``files`` (the
        names written) and, with ``c``, ``binary`` (the path of ``main``).

    Raises
    ------
    CheckpointError
        No run.json, no ``observer_<variant>.pt``, a checkpoint that is not an observer or was
        trained for another system.
    DeployError
        Unknown variant, an output folder that cannot be written.
    CompilerNotFoundError
        With ``c``: no C compiler; the CasADi files and C sources are written nevertheless.
    """
    run_dir = Path(run_dir)
    if variant is None:
        variant = chosen_variant(run_dir)
        log.info("exporting %s (the run's choice on its validation trajectories)", variant)
    try:
        full = canonical_variant(variant, learned=True)
    except ConfigError as exc:
        raise DeployError(str(exc)) from None
    cfg = _run_config(run_dir)
    if system is None:
        if cfg.get("system") is None:
            raise DeployError(f"{run_dir}/run.json records no system spec (the run was made "
                              "from a SymbolicSystem object); pass system= to export_run")
        system = get_system(cfg["system"])
    if cfg.get("fingerprint") not in (None, system.fingerprint):
        from .pipeline import _another_model
        raise CheckpointError(_another_model(run_dir, cfg, system, cfg.get("system")))
    if cfg.get("fingerprint") is not None:  # a folder that mixes two runs is refused
        from .pipeline import check_run_folder
        check_run_folder(run_dir, cfg)
    ckpt = observer_path(run_dir / "stage2", full)
    obs = load_observer(ckpt, system, variant=full)
    out = Path(out) if out is not None else run_dir / "export" / full
    with removed_if_left_empty(out):  # made now; removed again if nothing gets written
        check_writable(out)
        return _export(run_dir, cfg, system, obs, full, out, c)


def _export(run_dir: Path, cfg: dict, system, obs, full: str, out: Path, c: bool) -> dict:
    fns = to_casadi(obs, name=FUNCTION_PREFIX)
    files = []
    for key, f in fns.items():
        save_function(f, out / f"{key}.casadi")
        files.append(f"{key}.casadi")
    functions = {key: dict(signature(f), file=f"{key}.casadi") for key, f in fns.items()}
    info_path = run_dir / "stage1" / "info_inv.pt"
    if info_path.is_file():
        try:
            info = load_info_inv(info_path, expect={"fingerprint": system.fingerprint})
        except KKLError as exc:
            log.warning("P̂⁻¹ not exported: %s", exc)
        else:
            f = to_casadi(info, name="info_inv")
            save_function(f, out / "info_inv.casadi")
            files.append("info_inv.casadi")
            functions["info_inv"] = dict(signature(f), file="info_inv.casadi")
    lo, hi = (np.asarray(b, float) for b in system.domain)
    meta = {"format": FORMAT, "variant": full, "system": system.name,
            "system_spec": cfg.get("system"), "fingerprint": system.fingerprint,
            "nx": obs.nx, "ny": obs.ny, "nz": obs.nz, "dt": _protocol_dt(run_dir),
            "Q": obs.meta.get("Q", cfg.get("Q")), "R": obs.meta.get("R", cfg.get("R")),
            "domain": [lo.tolist(), hi.tolist()], "xhat0_default": (0.5 * (lo + hi)).tolist(),
            "preset": obs.meta.get("preset"), "seed": obs.meta.get("seed"),
            "trained_dtype": str(obs.dtype).replace("torch.", ""),
            "functions": functions,
            "protocol_version": PROTOCOL_VERSION, "sample_alignment": _ALIGNMENT,
            "usage": _USAGE_U if obs.nu else _USAGE,
            "versions": {"kkl_casadi": __version__, "casadi": ca.__version__}}
    if obs.nu:
        meta["nu"] = obs.nu
        meta["input_domain"] = [np.asarray(b, float).tolist() for b in system.input_domain]
    if c:
        files += write_c_sources(out, fns, meta)
        meta["c"] = {"sources": [f"{C_BASENAME}.c", f"{C_BASENAME}.h", "main.c"],
                     "build": "cc " + " ".join(BUILD_CMD),
                     "run": ("./main [xhat0 ...] < recording.csv  (one sample 't_k y_k u_k' "
                             "per line, a header allowed, the times increasing; prints xhat_k "
                             "per line, one line per sample)" if obs.nu else
                             "./main [xhat0 ...] < recording.csv  (one sample 't_k y_k' per "
                             "line, a header allowed, the times increasing; prints xhat_k per "
                             "line, one line per sample)")}
    atomic_write_json(out / "observer.json", meta)
    files.append("observer.json")
    result = dict(meta, out=str(out), files=files)
    if c:
        try:
            result["binary"] = str(build_c(out))
        except CompilerNotFoundError as exc:
            raise CompilerNotFoundError(
                f"{exc}; the CasADi files and C sources are written to {out}: build them "
                f"later with `cc {' '.join(BUILD_CMD)}` there") from None
        files.append("main")
    return result
