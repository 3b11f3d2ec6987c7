"""The trainings of one run in parallel worker processes (``kkl-casadi run --jobs N``).

A run trains two stage-1 networks (the main R and, for §6.3, the comparison R) and, on each,
its stage-2 variants, and fits ``kkl_regress`` (no stage 1).  They form a small task graph:
every stage-2 variant waits only for the stage-1 network of its R; ``kkl_regress`` is ready
from the start.  :func:`train_parallel` executes that graph on ``jobs`` worker
processes of this machine, longest tasks first, each with the run's fixed torch thread count
(:data:`~.pipeline.TRAIN_THREADS`, so that the numbers equal those of a serial run).
Every task writes its checkpoint into the run directory exactly as the serial run does; the
pipeline then resumes from those checkpoints (:func:`~.pipeline.run` loads them, nothing is
trained twice), so the parallel path adds no second way of producing a result.

A stage-2 task is handed to a worker only after the stage-1 task of its R has returned, so a
worker only ever reads a finished, atomically written stage-1 checkpoint.
"""

from __future__ import annotations

import logging
import os
import signal
import time
from pathlib import Path
from typing import Any

from ..errors import ConfigError

log = logging.getLogger(__name__)

#: stage-2 variants in the order they are handed to free workers (longest first, measured on
#: the quick preset: docs/results.md, wall time); both stage-1 trainings come before them.
#: ``kkl_regress`` needs no stage 1: it is ready from the start
_ORDER = ("kkl_opt_latent", "kkl_opt", "kkl_regress", "kkl_contract", "kkl_heuristic")
_REGRESS = "kkl_regress"


def default_jobs(device: str = "cpu") -> int:
    """Workers of ``kkl-casadi run`` without ``--jobs``: on CPU the machine's cores, at most 4
    (the longest chain, stage 1 then the slowest variant, bounds the gain beyond that); 1 on
    a GPU, which the trainings would only share."""
    if str(device).split(":")[0] != "cpu":
        return 1
    return max(1, min(os.cpu_count() or 1, 4))


def _stop(signum, frame):
    # SIGTERM from the parent: unwind the task (an atomic write in progress removes its temp
    # file), hand the exception back, and leave the pool cleanly on its shutdown sentinel
    raise SystemExit(128 + signum)


#: the task a worker is running, for its log records ("R stage1", "compare_R opt", ...)
_TASK = "idle"


class _TaskLabel(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        record.msg = f"[{_TASK}] {record.msg}"
        return True


def _watch_parent(parent: int, grace: float) -> None:
    # a parent killed without stopping its workers (SIGKILL, an uncaught signal) leaves them
    # orphaned: stop as the parent would have, then leave for good, whatever the task does
    while os.getppid() == parent:
        time.sleep(1.0)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace)
    os._exit(128 + signal.SIGTERM)


def guard_worker(parent: int, grace: float = 10.0) -> None:
    """Signal handling of a worker process started by ``parent`` (a pool initializer).

    Ctrl-C reaches the parent, which stops the workers (SIGTERM); a worker must not die of it
    on its own, half-way through a task the parent still waits for.  SIGTERM unwinds the task
    (:func:`_stop`).  A daemon thread watches the parent: once it is gone, the worker stops
    itself the same way and exits ``grace`` seconds later at the latest.
    """
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop)
    threading.Thread(target=_watch_parent, args=(parent, grace), name="kkl-parent-watch",
                     daemon=True).start()


def _worker_init(threads: int, level: int, queue, parent: int) -> None:
    import logging.handlers

    import torch

    guard_worker(parent)
    # log records go to the parent, which prints them through its own handlers (above its
    # progress bar), labelled with the task they come from
    handler = logging.handlers.QueueHandler(queue)
    handler.addFilter(_TaskLabel())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    torch.set_num_threads(threads)


def _set_task(label: str) -> None:
    global _TASK
    _TASK = label


class _Relay:
    """Parent side of the workers' log queue: a daemon thread hands each record to the logger
    of its name in this process (so its handlers and level apply).  :meth:`stop` waits a few
    seconds at most: a worker killed half-way through a write cannot hang the run."""

    def __init__(self, queue):
        import threading

        self.queue, self.done = queue, threading.Event()
        self.thread = threading.Thread(target=self._loop, name="kkl-log-relay", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        import queue as q

        while True:
            try:
                record = self.queue.get(timeout=0.1)
            except q.Empty:
                if self.done.is_set():
                    return
                continue
            except (EOFError, OSError):
                return
            logger = logging.getLogger(record.name)
            if logger.isEnabledFor(record.levelno):
                logger.handle(record)

    def stop(self) -> None:
        self.done.set()
        self.thread.join(timeout=5.0)
        self.queue.cancel_join_thread()
        self.queue.close()


def _stage1_task(spec: str, Q, R, preset: str, seed: int, out: str, device: str,
                 label: str) -> float:
    from ..riccati import train_info_inv
    from ..systems import get_system

    _set_task(label)
    t0 = time.perf_counter()
    train_info_inv(get_system(spec), Q, R, preset=preset, seed=seed, out=Path(out),
               device=device, progress=False)
    return time.perf_counter() - t0


def _stage2_task(spec: str, Q, R, preset: str, seed: int, stage1: str, out: str,
                 variant: str, device: str, label: str, evaluation: dict | None = None
                 ) -> float:
    from ..kkl import train_observer
    from ..riccati import load_info_inv
    from ..systems import get_system

    _set_task(label)
    t0 = time.perf_counter()
    if variant == _REGRESS:   # no stage 1 (the pipeline's own call, for the same files)
        from ..errors import DataError
        from ..kkl import train_regression_kkl
        try:
            train_regression_kkl(get_system(spec), preset=preset, seed=seed, out=Path(out),
                                 progress=False, evaluation=evaluation)
        except DataError:     # the run records it (pipeline.fit_regress) and goes on
            pass
        return time.perf_counter() - t0
    info = load_info_inv(stage1, map_location=device)
    train_observer(get_system(spec), info, Q, R, variant=variant, preset=preset, seed=seed,
                   out=Path(out), device=device, progress=False)
    return time.perf_counter() - t0


def train_parallel(spec: str, branches: dict[str, dict[str, Any]], *, preset: str, seed: int,
                   device: str, jobs: int, threads: int = 1, progress: bool = True
                   ) -> dict[str, float]:
    """Train every branch's stage 1 and stage-2 variants on ``jobs`` worker processes.

    Parameters
    ----------
    spec : str
        The system as a catalogue name or ``package.module:function`` (each worker builds it).
    branches : {key: {"Q": ..., "R": ..., "out": Path, "variants": [variant, ...]}}
        One entry per weight R; ``out`` is the directory holding ``stage1/`` and ``stage2/``;
        a branch with ``kkl_regress`` among its variants gives its validation's protocol
        fields as ``"regress_evaluation"``.
    preset, seed, device : as :func:`~.pipeline.run`
    jobs : int
        Worker processes (≥ 2).
    threads : int
        torch threads of each worker.
    progress : bool
        A tqdm bar over the trainings (the workers log instead of drawing bars).

    Returns
    -------
    dict
        Seconds of each task, keyed ``"<key>/stage1"`` and ``"<key>/<variant>"``.

    Raises
    ------
    The first error of a worker (or KeyboardInterrupt), after the other workers are stopped;
    their finished checkpoints stay, so rerunning resumes.
    """
    import concurrent.futures as cf
    import multiprocessing as mp

    from tqdm.auto import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    level = logging.getLogger().getEffectiveLevel()
    seconds: dict[str, float] = {}
    # ready tasks, handed to a worker only when one is free, the longest first: queued in
    # the executor they would run first come, first served
    ready = [(key, "stage1") for key in branches]
    ready += [(key, _REGRESS) for key, b in branches.items() if _REGRESS in b["variants"]]
    n_tasks = len(branches) + sum(len(b["variants"]) for b in branches.values())
    bar = tqdm(total=n_tasks, desc=f"trainings ({jobs} workers)", disable=not progress,
               leave=False, dynamic_ncols=True)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    relay = _Relay(queue)
    try:
        with logging_redirect_tqdm(tqdm_class=tqdm), bar, cf.ProcessPoolExecutor(
                max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                initargs=(threads, level, queue, os.getpid())) as ex:
            log.info("%d trainings on %d worker processes (%d torch thread%s each)",
                     n_tasks, jobs, threads, "" if threads == 1 else "s")
            try:
                _run_graph(ex, jobs, branches, ready, seconds, bar,
                           (spec, preset, seed, device))
            except BaseException:
                stop_workers(ex)
                raise
    finally:
        relay.stop()  # after the pool: what the workers logged last is printed
    return seconds


def _run_graph(ex, jobs: int, branches: dict, ready: list, seconds: dict, bar, args) -> None:
    """Hand the ready tasks to free workers, longest first, until every task has returned;
    a stage-1 task that returns makes the stage-2 variants of its R ready."""
    import concurrent.futures as cf

    spec, preset, seed, device = args
    running: dict = {}
    while ready or running:
        ready.sort(key=lambda kt: -1 if kt[1] == "stage1" else _ORDER.index(kt[1]))
        while ready and len(running) < jobs:
            key, task = ready.pop(0)
            b = branches[key]
            if task == "stage1":
                fut = ex.submit(_stage1_task, spec, b["Q"], b["R"], preset, seed,
                                str(b["out"] / "stage1"), device, f"{key} {task}")
            else:
                fut = ex.submit(_stage2_task, spec, b["Q"], b["R"], preset, seed,
                                str(b["out"] / "stage1"), str(b["out"] / "stage2"), task,
                                device, f"{key} {task}", b.get("regress_evaluation"))
            running[fut] = (key, task)
        done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
        for fut in done:
            key, task = running.pop(fut)
            try:
                seconds[f"{key}/{task}"] = fut.result()  # a worker's error is raised here
            except cf.process.BrokenProcessPool as exc:
                raise ConfigError(
                    f"a training worker process died during {key} {task} ({exc}); out of "
                    "memory? Rerun with fewer --jobs: finished trainings are kept") from exc
            log.info("trainings: %d of %d done (%s%s, %.0f s)", len(seconds), bar.total,
                     "stage 1" if task == "stage1" else f"stage 2 {task}",
                     "" if key == "R" else f" with the {key.replace('_', ' ')}",
                     seconds[f"{key}/{task}"])
            bar.update(1)
            bar.set_postfix_str(f"{key} {task} done")
            if task == "stage1":
                ready += [(key, v) for v in branches[key]["variants"] if v != _REGRESS]


def stop_workers(ex) -> None:
    """Stop the workers of ``ex`` now (a failed training, Ctrl-C or SIGTERM) instead of
    waiting for their trainings (every checkpoint is written by an atomic rename, so a killed
    worker leaves its last one intact, and rerunning the command resumes from it)."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(timeout=30)
        if proc.is_alive():  # stuck outside Python code: no clean exit possible
            proc.kill()
