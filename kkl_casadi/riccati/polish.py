"""Stage-1 polish after Adam: full-batch L-BFGS or subsampled Levenberg–Marquardt.
"""

from __future__ import annotations

import copy
import logging
import math
import time

import torch

from ..options import torch_dtype

log = logging.getLogger(__name__)


def _lbfgs_chunks(model, cfg, lbfgs_state, loss_fn):
    """``run(n)``: at most ``n`` L-BFGS evaluations of the full-batch ``loss_fn()``; the
    optimizer (its state goes into the checkpoint)."""
    lb = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=1, max_eval=1,
                           history_size=int(cfg["polish_history"]), tolerance_grad=0.0,
                           tolerance_change=0.0, line_search_fn="strong_wolfe")
    if lbfgs_state is not None:
        lb.load_state_dict(lbfgs_state)

    def run(n):
        count = [0]

        def closure():
            lb.zero_grad(set_to_none=True)
            loss = loss_fn()
            loss.backward()
            count[0] += 1
            return loss

        lb.param_groups[0]["max_eval"] = lb.param_groups[0]["max_iter"] = n
        loss = float(lb.step(closure).detach())
        return count[0], loss, count[0] > 0

    return run, lb


def _lm_chunks(model, state, rows_at, cfg):
    """``run(n)``: ``n`` Levenberg–Marquardt steps (:func:`~kkl_casadi.least_squares.lm_step`)
    on the rows ``rows_at(k)`` of step ``k``; the damping is carried in ``state``, and the CG
    iterations of matrix-free steps counted in ``state["lm_cg_products"]``."""
    from ..least_squares import lm_step

    def run(n):
        accepted, loss = 0, math.nan
        for i in range(n):
            res = lm_step(model, rows_at(state["polish_evals"] + i), state["lm_mu"],
                          gram_dtype=torch_dtype(cfg["lm_gram"]), cg_iters=cfg["lm_cg_iters"],
                          cg_rtol=cfg["lm_cg_rtol"])
            state["lm_mu"] = res["mu"]
            state["lm_cg_products"] = state.get("lm_cg_products", 0) + res.get("cg_iters", 0)
            accepted += res["accepted"]
            loss = res["loss_after"]
        return n, loss, accepted > 0

    return run


def _polish(model, best_sd, state, cfg, units, *, run, save, val_loss, progress, name):
    """Polish after Adam in chunks of ``polish_chunk`` units (L-BFGS evaluations or LM steps,
    ``run(n) -> (done, loss, progressed)``); after each chunk the validation loss is taken,
    the best weights kept and the checkpoint written (``save()``, with the optimizer state, so
    a resume continues exactly).  ``units`` limits the chunks run in this call.  Returns the
    best state dict."""
    from tqdm.auto import tqdm

    chunk = int(cfg["polish_chunk"])
    total = int(cfg["polish_iters"])
    bar = tqdm(total=total, initial=min(state["polish_evals"], total), disable=not progress,
               desc=f"stage1 polish ({cfg['polish_method']}) {name}", unit="it")
    t0 = time.perf_counter()
    done_units = 0
    model.train()
    while state["polish_evals"] < cfg["polish_iters"] and (units is None or done_units < units):
        done, loss, progressed = run(min(chunk, cfg["polish_iters"] - state["polish_evals"]))
        state["polish_evals"] += done
        v = val_loss()
        state["polish_history"].append([state["polish_evals"], loss, v])
        finite = math.isfinite(v) and all(bool(torch.all(torch.isfinite(p)))
                                          for p in model.parameters())
        if finite and v < state["best_val"]:
            state.update(best_val=v, best_epoch=state["epoch"])
            best_sd = copy.deepcopy(model.state_dict())
        # an L-BFGS line search may take a few more evaluations than asked: the bar stops at
        # its total
        bar.update(max(0, min(state["polish_evals"], total) - bar.n))
        bar.set_postfix(loss=f"{loss:.3g}", val=f"{v:.3g}")
        log.debug("polish %d loss %.4g val %.4g", state["polish_evals"], loss, v)
        if not finite or not progressed:
            log.warning("stage-1 polish stopped after %d (%s); keeping the best weights",
                        state["polish_evals"], "non-finite" if not finite else "no progress")
            model.load_state_dict(best_sd)
            state["polish_done"] = True
        state["polish_done"] = state["polish_done"] or \
            state["polish_evals"] >= cfg["polish_iters"]
        done_units += 1
        state["seconds"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        save()
        if state["polish_done"]:
            break
    bar.close()
    return best_sd
