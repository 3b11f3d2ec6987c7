"""Checkpoints of stage 1 written before an option existed: the value they were trained
under (:data:`ADDED_OPTIONS`, :func:`as_trained`), and a finished run's saved metrics that a
rerun with the same options returns as they are (:func:`saved_metrics`)."""

from __future__ import annotations

import json
from pathlib import Path

from ..options.stage1 import lm_sizes
from ..weights import same_weight
from .checkpoint import METRICS_NAME

__all__ = ["ADDED_OPTIONS", "as_trained", "saved_metrics"]

#: options added after checkpoints were first written, with the value an older checkpoint
#: was trained under (it resumes when the run keeps that value)
ADDED_OPTIONS = {"traj_fraction": 0.0, "traj_horizon": 30.0, "traj_speed": 0.0,
                  "val_metric": "plain", "lm_max_rows": 0, "lm_solver": "cholesky",
                  "lm_cg_iters": 200, "lm_cg_rtol": 1e-6}


def as_trained(old: dict, new: dict, nx: int) -> dict:
    """The options a stage 1 recorded in ``old`` was trained under, keys added since filled in
    (``ADDED_OPTIONS``). A run from before ``lm_max_rows`` had no cap: it counts as trained
    under the new cap when that cap leaves its LM sizes unchanged."""
    full = dict(ADDED_OPTIONS, **old)
    if "lm_max_rows" not in old:
        capped = dict(full, lm_max_rows=new["lm_max_rows"])
        if lm_sizes(capped, nx) == lm_sizes(full, nx):
            full["lm_max_rows"] = capped["lm_max_rows"]
    return full


def saved_metrics(out, cfg, seed, Qn, Rn, nx) -> dict | None:
    """The ``stage1.json`` of a finished run made with these options, or None."""
    path = Path(out) / METRICS_NAME if out is not None else None
    if path is None or not path.is_file():
        return None
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    # stage1.json has no LM sizes; they are this preset's, as the checkpoint's resume checked
    recorded = dict({k: m[k] for k in ADDED_OPTIONS if k in m}, lm_rows=cfg["lm_rows"],
                    lm_sup_rows=cfg["lm_sup_rows"])
    trained = as_trained(recorded, cfg, nx)
    same = (m.get("completed") is True and m.get("seed") == seed
            and m.get("preset") == cfg["name"] and m.get("n_train") == cfg["n_train"]
            and all(trained[k] == cfg[k] for k in ADDED_OPTIONS)
            and same_weight(m.get("Q"), Qn) and same_weight(m.get("R"), Rn))
    return m if same else None
