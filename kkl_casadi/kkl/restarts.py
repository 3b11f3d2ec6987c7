"""Restarts of a stage-2 training: the seeds (:func:`restart_seed`), the validation
trajectories that score them (:func:`validation_seed`, :func:`trajectory_score`), and the
choice of the best (:func:`best_restart`)."""

from __future__ import annotations

import logging

import torch

from ..evaluation.metrics import evaluate_observers
from ..options.stage2 import ADDED_OPTIONS, RESTART_KEYS
from ..seeding import generator
from .checkpoint import restarts_dir
from .model import KKLObserver
from .objective import evaluate_losses, selection_loss
from .run import TrainingRun, finish_run, train_run

log = logging.getLogger(__name__)

__all__ = ["best_restart", "restart_seed", "trajectory_score", "validation_seed"]

_RESTART = 104_729     # offset of the restart seeds' generator (restart_seed)
_VALIDATION = 130_363  # offset of the validation trajectories' seed (validation_seed)


def restart_seed(seed: int, r: int) -> int:
    """Seed of restart ``r`` of a stage-2 training with ``seed``: ``seed`` itself for
    ``r = 0`` (one restart is the plain training), else a draw of ``(seed, r)`` that no small
    run seed repeats."""
    if r == 0:
        return int(seed)
    g = generator(seed, mult=4_000_037, offset=_RESTART + r)
    return int(torch.randint(0, 2 ** 62, (1,), generator=g))


def validation_seed(seed: int) -> int:
    """Seed of the validation trajectories that choose among the restarts of a run with
    ``seed``: a draw of ``seed``, never a small run seed, so the test trajectories of a run
    (drawn with the run seed itself) take no part in the choice."""
    g = generator(seed, mult=6_000_011, offset=_VALIDATION)
    return int(torch.randint(0, 2 ** 62, (1,), generator=g))


def trajectory_score(observer: KKLObserver, system, seed: int, n_traj: int,
                     device=None) -> tuple[float, int]:
    """``(rmse, diverged)`` of ``observer`` in Test M (the evaluation protocol: measurement
    noise, RMSE over t ∈ [15, 30] s, diverged = trajectories with |x̂| > 100 or not finite) on
    ``n_traj`` validation trajectories drawn with :func:`validation_seed` ``(seed)``."""
    block = evaluate_observers(system, {"k": observer}, test="M", n_traj=n_traj,
                               seed=validation_seed(seed), progress=False,
                               keep_trajectories=False, device=device).block
    return float(block["M"]["k"]["rmse"]), int(block["M"]["k"]["diverged"])


def best_restart(run: TrainingRun, system, info, Qm, Rm, preset, out, dev, progress,
                 resume) -> None:
    """Train ``restarts`` observers from the seeds :func:`restart_seed` (each resumable, in
    ``out/restarts_<variant>/r<k>``, a plain training with its seed) and put the best into
    ``run``.

    ``restart_select = "trajectories"`` (default): the fewest diverged, then the lowest RMSE
    of :func:`trajectory_score` on ``restart_traj`` validation trajectories.  ``"loss"``: the
    lowest :func:`selection_loss` on the validation points of ``run`` (drawn from the run's
    seed; no restart trains on them: restart 0 draws them as its validation set, the others
    draw their own data), with the same ball perturbations of ℓ_opt for every restart.
    """
    cfg, variant = run.cfg, run.variant
    one = dict(cfg, **{k: ADDED_OPTIONS[k] for k in RESTART_KEYS})
    scores, diverged, seeds, secs = [], [], [], 0.0
    best = None
    for r in range(cfg["restarts"]):
        s_r = restart_seed(run.seed, r)
        log.info("stage 2 %s: restart %d of %d (seed %d)", variant, r + 1, cfg["restarts"], s_r)
        sub = TrainingRun(system, info, Qm, Rm, variant, preset, s_r, one,
                   None if out is None else restarts_dir(out, variant) / f"r{r}", dev)
        if resume:
            sub.resume()
        if sub.start < sub.total:  # a finished restart is only reloaded
            train_run(sub, progress)
            if sub.ckpt is not None:
                finish_run(sub, info, preset)
        sub.model.eval()
        if cfg["restart_select"] == "trajectories":
            sc, dv = trajectory_score(sub.observer, system, run.seed, cfg["restart_traj"],
                                      device=dev)
        else:
            m = evaluate_losses(sub.observer, info, Rm, run.x_val, radius=cfg["radius"],
                                seed=run.seed)
            sc, dv = selection_loss(m, cfg, variant), 0
        scores.append(sc)
        diverged.append(dv)
        seeds.append(s_r)
        secs += sub.elapsed
        if best is None or (dv, sc) < (diverged[best[0]], scores[best[0]]):  # first of ties
            best = (r, sub)
        log.info("stage 2 %s: restart %d %s score %.4e", variant, r + 1,
                 cfg["restart_select"], scores[-1])
    r, sub = best
    run.model.load_state_dict(sub.model.state_dict())
    run.history, run.lm_state = list(sub.history), dict(sub.lm_state)
    # the chosen restart's phase, with its own trajectories (l_traj is reported on its windows)
    run.shoot_best, run.shoot, run.shoot_val = sub.shoot_best, sub.shoot, sub.shoot_val
    run.start, run.elapsed = run.total, secs
    run.meta["restart"] = {"chosen": r, "seeds": seeds, "select": cfg["restart_select"],
                           "score": scores}
    if cfg["restart_select"] == "trajectories":
        run.meta["restart"]["diverged"] = diverged
    log.info("stage 2 %s: kept restart %d of %d (%s score %.4e)", variant, r + 1,
             cfg["restarts"], cfg["restart_select"], scores[r])
