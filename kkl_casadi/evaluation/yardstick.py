"""The yardstick: the strongest filter given the same information, defined once.

Every ratio the project reports ("best learned / yardstick") divides by the **yardstick** of
its test: the lowest RMSE among the filters run with the run's own Q, R and S₀ —
:data:`FILTERS`, the sampled-data EKF (``ekf``), the UKF (``ukf``) and the continuous-time
EKF (``ekf_ct``).  ``pgain`` and the MHE are reported beside it but are not the yardstick.

:func:`yardstick_name` picks it from a test's metrics; :func:`compare_with_yardstick` gives,
for the learned observers of an evaluation, the ratio over all trajectories and the ratio
over the trajectories where both the observer and the yardstick converged, with the counts —
the ``yardstick`` block of metrics.json.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from ..options.variants import LEARNED  # the learned observers, in the order that breaks a tie

__all__ = ["FILTERS", "LEARNED", "compare_with_yardstick", "ratio_over", "yardstick_name"]

#: The filters that compete for the yardstick, in the order that breaks a tie.
FILTERS = ("ekf", "ukf", "ekf_ct")



def _rmse(m: Mapping | None) -> float:
    v = None if m is None else m.get("rmse")
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else math.inf


def yardstick_name(test_block: Mapping[str, Mapping], filters: Iterable[str] = FILTERS
                   ) -> str | None:
    """The filter of ``filters`` with the lowest RMSE (over all trajectories) in
    ``test_block = {observer: metrics}``; a filter with an infinite RMSE (a diverged
    trajectory) is taken only when every filter has one.  None when no filter was run."""
    present = [f for f in filters if f in test_block]
    if not present:
        return None
    return min(present, key=lambda f: (_rmse(test_block[f]), present.index(f)))


def ratio_over(num: Any, den: Any) -> float | None:
    """``num / den`` for finite RMSEs with ``den > 0``; None otherwise (never a division by
    inf or 0)."""
    try:
        n, d = float(num), float(den)
    except (TypeError, ValueError):
        return None
    if not (math.isfinite(n) and math.isfinite(d) and d > 0):
        return None
    return n / d


def compare_with_yardstick(result: Any, learned: Iterable[str] = LEARNED,
                           filters: Iterable[str] = FILTERS) -> dict:
    """Each learned observer of an evaluation against the yardstick of each test.

    Parameters
    ----------
    result : :class:`~kkl_casadi.evaluation.metrics.EvaluationResult` with its trajectories
        (``keep_trajectories=True``)
    learned, filters : the observers compared, and the yardstick's candidates

    Returns
    -------
    dict ``{test: {"observer", "rmse", "diverged", "candidates": {filter: rmse},
    "ratios": {name: {"ratio", "ratio_both", "n_both", "diverged", "diverged_ok"}}}}``:
    ``ratio`` is the RMSE over all trajectories divided by the yardstick's (None when either is
    not finite), ``ratio_both`` the same over the trajectories where neither diverged
    (``n_both`` of them), ``diverged_ok`` whether the observer diverged on no more
    trajectories than the yardstick.
    """
    from .metrics import diverged_mask, per_trajectory_mse

    out: dict = {}
    p = result.block.get("protocol", {})
    window = p.get("t_window", (15.0, 30.0))
    bound = p.get("div_bound", 100.0)
    for test, run in result.runs.items():
        block = result.block[test]
        name = yardstick_name(block, filters)
        if name is None:
            continue
        ys = block[name]
        entry = {"observer": name, "rmse": ys.get("rmse"), "diverged": ys.get("diverged"),
                 "candidates": {f: block[f].get("rmse") for f in filters if f in block},
                 "ratios": {}}
        x, t = run.plant.x, run.plant.t
        est = run.estimates
        if name not in est:
            out[test] = entry
            continue
        ys_mse = per_trajectory_mse(x, est[name], t, window)
        ys_div = diverged_mask(est[name], bound)
        for obs in learned:
            if obs not in block or obs not in est:
                continue
            mse = per_trajectory_mse(x, est[obs], t, window)
            div = diverged_mask(est[obs], bound)
            both = ~(div | ys_div)
            n_both = int(both.sum())
            r_both = None
            if n_both:
                r_both = ratio_over(np.sqrt(np.mean(mse[both])), np.sqrt(np.mean(ys_mse[both])))
            entry["ratios"][obs] = {
                "ratio": ratio_over(block[obs].get("rmse"), ys.get("rmse")),
                "ratio_both": r_both, "n_both": n_both, "diverged": int(div.sum()),
                "diverged_ok": bool(int(div.sum()) <= int(ys_div.sum()))}
        out[test] = entry
    return out
