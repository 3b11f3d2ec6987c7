"""The main job: stage 1 → stage 2 (+ baselines) → evaluation → metrics, figures, report.

``run(system, preset=..., R=..., seed=..., out=...)`` is what ``kkl-casadi run`` calls;
``evaluate(out)`` re-runs only the evaluation from the saved models.  Every stage checkpoints
into ``out`` and resumes from it; every file is written atomically.

Layout of ``out``::

    run.json                    what was asked (system spec, preset, Q, R, seed): used by evaluate
    stage1/                     info_inv.pt, stage1.json            (main R)
    stage2/                     observer_<variant>.pt, stage2_<variant>.json (kkl_regress too,
                                for a system without known inputs: no stage 1)
    compare_R/stage1, stage2    the COMPARE observers trained with the other R (Figs 3–4, §6.3)
    metrics.json                every metric (schema in docs/design.md)
    report.md                   the metrics with what they mean (evaluation/report.py)
    *.png                       figures
"""

from __future__ import annotations

import contextlib
import json
import logging
import platform
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from .._version import __version__
from ..storage import (atomic_write_json, atomic_write_text, check_output_dir, output_dir,
                       remove_empty_dirs)
from ..device import resolve_device, torch_threads
from ..errors import CheckpointError, ConfigError
from ..kkl.checkpoint import observer_path, stage2_json_path
from .folders import (check_run_dir, check_run_folder, check_stage_folder,  # noqa: F401
                      checkpoint_files, comparison_weight, read_run_json)
from ..options import REGRESS, VARIANTS
from ..evaluation.inputs import check_input, default_signal, parse_input, signal_from_dict
from ..evaluation.protocol import PROTOCOL_VERSION
from ..seeding import check_seed
from ..systems import get_system
from ..weights import plant_weights

log = logging.getLogger(__name__)

#: evaluation budget per preset: the protocol's (the plant's own where it has one); the smoke
#: preset, a plumbing check of untrained models, scores 6 trajectories over 10 s
EVAL = {"smoke": dict(n_traj=6, horizon=10.0, t_window=(5.0, 10.0)),
        "quick": dict(n_traj=100), "paper": dict(n_traj=100)}
#: the tests of a run: the protocol's M and W, and N (Test M without its noise: the bias)
TESTS = ("M", "W", "N")
#: torch CPU threads of every training of a run, in this process and in the workers of
#: ``jobs > 1`` alike: the result of a training depends on the thread count (reduction order),
#: so a fixed count gives the same numbers for a seed on any machine and any ``jobs``; the
#: evaluation runs on it too
TRAIN_THREADS = 1
#: the evaluation's rollouts (:func:`evaluate`): compiled where possible, or torch throughout
ENGINES = ("auto", "torch")
#: learned observers also trained with the comparison weight R (§6.3), per preset: the best
#: variant everywhere, and the paper's own form on the paper preset; the first is drawn in
#: weights_R_comparison_W.png
COMPARE = {"smoke": ("kkl_opt_latent",), "quick": ("kkl_opt_latent",),
           "paper": ("kkl_opt_latent", "kkl_opt")}


def _versions() -> dict:
    import casadi
    import control
    import scipy
    return {"kkl_casadi": __version__, "torch": torch.__version__, "casadi": casadi.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "control": control.__version__,
            "python": platform.python_version()}


def default_out(system_name: str, preset: str) -> Path:
    """The output folder of ``kkl-casadi run`` without ``--out``: ``runs/<system>_<preset>``."""
    return Path("runs") / f"{system_name}_{preset}"


def compare_name(R: np.ndarray, observer: str = "kkl_opt") -> str:
    """Metrics key of ``observer`` (kkl_opt, or the pgain / ekf references) run with the
    comparison weight R."""
    return observer + "_R" + (f"{R[0, 0]:g}" if np.allclose(R, R[0, 0] * np.eye(len(R)))
                              else "other")


def _r_label(R: np.ndarray) -> str:
    if np.allclose(R, R[0, 0] * np.eye(len(R))):
        return f"R = {R[0, 0]:g}"
    return "R = " + np.array2string(R, precision=3)


def regress_skipped(system) -> str | None:
    """Why a run of ``system`` fits no ``kkl_regress`` (None where it does): the regression
    KKL filters the outputs of an autonomous plant, so a system with known inputs skips it."""
    if getattr(system, "nu", 0):
        return (f"{REGRESS} not fitted: {system.name} has known inputs (nu = {system.nu}), "
                "and the regression KKL is for autonomous systems; choose another variant "
                "(the stage-2 variants take known inputs)")
    return None


def fit_regress(system, preset: str, seed: int, out: Path, progress: bool):
    """``kkl_regress`` of a run into ``out`` (its stage2/ folder): ``(observer, metrics)``,
    or ``(None, {"variant", "not_trained"})`` where the plant gives it nothing to fit (a
    :class:`~kkl_casadi.errors.DataError`: an output that does not move, trajectories that
    leave the domain), written to ``stage2_kkl_regress.json`` so that the run goes on without
    it and ``evaluate`` says why."""
    from ..errors import DataError
    from ..kkl import train_regression_kkl
    try:
        return train_regression_kkl(system, preset=preset, seed=seed, out=out,
                                    progress=progress, evaluation=regress_evaluation(preset))
    except DataError as exc:
        why = f"{REGRESS} not fitted: {exc}"
        log.warning("%s; the run goes on without it", why)
        block = {"variant": REGRESS, "not_trained": why}
        atomic_write_json(stage2_json_path(out, REGRESS), block)
        return None, block


def regress_evaluation(preset: str) -> dict:
    """The protocol fields of ``kkl_regress``'s choice of rates: the run's own evaluation
    budget (:data:`EVAL`) without its number of trajectories."""
    return {k: v for k, v in EVAL[preset].items() if k != "n_traj"}


def run_variants(system) -> list[str]:
    """The learned observers a run of ``system`` trains: every stage-2 variant, and
    ``kkl_regress`` unless :func:`regress_skipped`."""
    return list(VARIANTS) + ([] if regress_skipped(system) else [REGRESS])


def _train_all(system, Q, R, preset, seed, out: Path, device, progress, variants):
    from ..kkl import train_observer
    from ..riccati import train_info_inv
    with torch_threads(TRAIN_THREADS):
        info, s1 = train_info_inv(system, Q, R, preset=preset, seed=seed, out=out / "stage1",
                              device=device, progress=progress)
        observers, s2 = {}, {}
        for name in variants:
            if name == REGRESS:   # no stage 1: the maps regressed on simulated trajectories
                obs, m = fit_regress(system, preset, seed, out / "stage2", progress)
                if obs is None:   # {"variant", "not_trained"}: the run goes on without it
                    s2[name] = m
                    continue
            else:
                obs, m = train_observer(system, info, Q, R, variant=name,
                                        preset=preset, seed=seed, out=out / "stage2",
                                        device=device, progress=progress)
            observers[name], s2[name] = obs, m
    return info, s1, observers, s2


def _load_all(system, out: Path, variants, device="cpu"):
    from ..kkl import load_observer
    from ..kkl.checkpoint import observer_path
    from ..riccati import load_info_inv
    info = load_info_inv(out / "stage1", map_location=device)
    return info, {name: load_observer(observer_path(out / "stage2", name), system,
                                      map_location=device)
                  for name in variants}


def _baselines(system, info, Q, R):
    """The reference observers of a run: the yardstick's filters (``ekf``, ``ukf``, ``ekf_ct``,
    all with the run's Q, R and S₀ = I), ``pgain`` and ``open_loop``."""
    from ..evaluation.baselines import EKF, UKF, EKFContinuous, OpenLoop, PGain
    return {"pgain": PGain(system, info, R), "ekf": EKF(system, Q, R),
            "ukf": UKF(system, Q, R), "ekf_ct": EKFContinuous(system, Q, R),
            "open_loop": OpenLoop(system)}


def _select_on_validation(system, kkl, seed, signal, device, n_traj) -> dict:
    """The learned observer to report and deploy, chosen before the test: the lowest Test-M
    RMSE on validation trajectories (initial states and noise from
    :func:`~kkl_casadi.evaluation.plant.validation_seed` of the run seed, never the test's)."""
    from ..evaluation.metrics import evaluate_observers
    from ..evaluation.plant import validation_seed
    from ..evaluation.yardstick import LEARNED
    vseed = validation_seed(seed)
    names = [n for n in LEARNED if n in kkl]
    ev = evaluate_observers(system, {n: kkl[n] for n in names}, test="M", seed=vseed,
                            u=signal, device=device, progress=False, n_traj=n_traj,
                            keep_trajectories=False, n_boot=1)
    rmse = {n: ev.block["M"][n]["rmse"] for n in names}
    finite = {n: v for n, v in rmse.items() if v is not None and np.isfinite(v)}
    chosen = min(finite, key=lambda n: (finite[n], names.index(n))) if finite else None
    log.info("validation (seed %d, %d trajectories, Test M): %s chosen", vseed, n_traj,
             chosen)
    return {"rule": "lowest Test-M RMSE on validation trajectories (own seed)",
            "seed": vseed, "n_traj": int(n_traj), "test": "M", "rmse": rmse,
            "chosen": chosen}


def run(system, *, preset: str = "quick", R: Any = None, Q: Any = None, seed: int = 0,
        out=None, device: str = "cpu", progress: bool = True, compare_R: bool = True,
        spec: str | None = None, test_input: Any = None, jobs: int = 1) -> dict:
    """The whole pipeline for one system; returns the metrics dict written to metrics.json.

    Parameters
    ----------
    system : str or SymbolicSystem
        Catalogue name (``vdp``, ``duffing``, ...) or ``package.module:function``.
    preset : {"smoke", "quick", "paper"}
    R, Q : scalar or matrix, optional
        Measurement / process weights; default the plant's ``system.weights`` (Q = I, R = 1
        unless the plant sets its own, e.g. R = 10⁻² for ``lorenz``).
    seed : int
    out : path-like, default ``runs/<system>_<preset>``
    device : {"cpu", "cuda"}
    compare_R : bool
        Also train the :data:`COMPARE` observers with the other weight (R = 1 ↔ 10⁻²) for
        Figs 3–4 and the §6.3 claim.
    test_input : signal or str, optional
        For a system with known inputs, the signal that drives the plant and every observer
        in the evaluation (a :class:`~kkl_casadi.evaluation.inputs.Multisine`, ``Constant``,
        or its command-line form, :func:`~kkl_casadi.evaluation.inputs.parse_input`);
        default the system's ``test_input`` or ``Multisine()``.  Recorded in run.json.
    jobs : int
        Worker processes for the trainings (:mod:`.parallel`): both stage-1 networks, then
        every stage-2 variant as soon as its stage 1 is done.  1 (default) trains in this
        process.  Every training runs on :data:`TRAIN_THREADS` torch threads, so the numbers
        do not depend on ``jobs``.  ``jobs > 1`` needs ``system`` as a name or
        ``module:function`` string.

    Every refusal comes before anything is written (:func:`check_run`): an output folder that
    cannot be made, or that holds a run or checkpoints made for another system, preset, seed,
    Q, R, comparison or input signal, is refused naming both values.  A run that fails
    before its first checkpoint (a model that stage 1 refuses, Ctrl-C during the Riccati
    targets) takes its ``run.json`` back, and the folder if it made it: the corrected rerun
    finds the folder as it was.
    """
    plan = _plan(system, preset=preset, R=R, Q=Q, seed=seed, out=out, device=device,
                 compare_R=compare_R, spec=spec, test_input=test_input, jobs=jobs)
    # every refusal is above, in _plan; the folder is made now
    with output_dir(plan.out) as out, _started(out, plan.record):
        return _run(plan, out, preset, device, progress, compare_R, jobs)


@contextlib.contextmanager
def _started(out: Path, record: dict):
    """Write run.json; if the run then fails before any checkpoint is written, remove it
    again (unless it was there before) and the empty stage folders, so that a failed run
    leaves no run.json behind to block the corrected rerun."""
    had = (out / "run.json").is_file()
    atomic_write_json(out / "run.json", record)
    try:
        yield
    except BaseException:
        if not checkpoint_files(out):
            if not had:
                with contextlib.suppress(OSError):
                    (out / "run.json").unlink()
            for sub in ("stage1", "stage2", "compare_R"):
                remove_empty_dirs(out / sub)
        raise


def _run(plan: RunPlan, out: Path, preset, device, progress, compare_R, jobs) -> dict:
    system, spec, seed, Qm, Rm = plan.system, plan.spec, plan.seed, plan.Q, plan.R
    signal, obs_check = plan.signal, plan.observability
    t0 = time.perf_counter()
    log.info("run %s preset=%s seed=%d -> %s", system.name, preset, seed, out)
    R2 = comparison_weight(Rm) if compare_R else None
    variants = run_variants(system)
    if regress_skipped(system):
        log.info("%s", regress_skipped(system))
    if jobs > 1:  # the trainings in worker processes; the calls below then resume from them
        from .parallel import train_parallel
        branches = {"R": {"Q": Qm, "R": Rm, "out": out, "variants": variants,
                          "regress_evaluation": regress_evaluation(preset)}}
        if compare_R:
            branches["compare_R"] = {"Q": Qm, "R": R2, "out": out / "compare_R",
                                     "variants": list(COMPARE[preset])}
        train_parallel(spec, branches, preset=preset, seed=seed, device=device, jobs=jobs,
                       threads=TRAIN_THREADS, progress=progress)
    info, s1, kkl, s2 = _train_all(system, Qm, Rm, preset, seed, out, device, progress,
                                   variants)
    extra = {}
    if compare_R:
        info2, _, kkl2, _ = _train_all(system, Qm, R2, preset, seed, out / "compare_R",
                                       device, progress, list(COMPARE[preset]))
        extra = {"R": R2, "observers": kkl2, "info": info2}
    t_train = time.perf_counter() - t0
    metrics = _evaluate(system, spec, preset, seed, Qm, Rm, info, kkl, s1, s2, extra, out,
                        device, progress, obs_check.to_dict(), signal)
    metrics["total_seconds"] = time.perf_counter() - t0
    metrics["wall_seconds"] = {"jobs": jobs, "training": t_train,
                               "evaluation": metrics["total_seconds"] - t_train}
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


class RunPlan(NamedTuple):
    """What :func:`check_run` resolved: the system, weights, signal, the run.json record and
    the output folder, all checked, nothing written."""

    system: Any
    spec: str | None
    seed: int
    Q: np.ndarray
    R: np.ndarray
    signal: Any
    observability: Any
    record: dict
    out: Path


def _plan(system, *, preset, R, Q, seed, out, device, compare_R, spec, test_input,
          jobs, warn=True) -> RunPlan:
    if preset not in EVAL:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(EVAL)}")
    resolve_device(device)
    seed = check_seed(seed)
    spec = spec if spec is not None else (system if isinstance(system, str) else None)
    system = get_system(system)
    Qm, Rm = plant_weights(system, Q, R)
    obs_check = system.check_observability()   # refuses y ⟂ x and unobservable systems
    for w in obs_check.warnings if warn else ():
        log.warning("%s: %s", system.name, w)
    signal = _test_input(system, test_input)
    _check_jobs(jobs, spec)
    record = {"system": spec, "system_name": system.name, "fingerprint": system.fingerprint,
              "preset": preset, "seed": seed, "Q": Qm.tolist(), "R": Rm.tolist(),
              "compare_R": bool(compare_R), "protocol_version": PROTOCOL_VERSION}
    if signal is not None:
        record["input"] = signal.to_dict()
    out = Path(out) if out is not None else default_out(system.name, preset)
    check_output_dir(out)
    typed = {k for k, v in (("Q", Q), ("R", R)) if v is not None}
    default_input = default_signal(system).to_dict() if signal is not None else None
    check_run_dir(out, record, typed, default_input)  # a refused run changes nothing on disk
    return RunPlan(system, spec, seed, Qm, Rm, signal, obs_check, record, out)


def check_run(system, *, preset: str = "quick", R: Any = None, Q: Any = None, seed: int = 0,
              out=None, device: str = "cpu", compare_R: bool = True, spec: str | None = None,
              test_input: Any = None, jobs: int = 1, warn: bool = True) -> RunPlan:
    """Every refusal of :func:`run` with these arguments, before anything is written: the
    options, the system, the weights, the input signal, and the output folder (default
    ``runs/<system>_<preset>``), which must be a folder that can be written and hold nothing
    made for another system, preset, seed, Q, R, comparison or input (run.json and every
    checkpoint).  Returns the resolved :class:`RunPlan`; raises what :func:`run` would
    (``warn=False``: without logging the system's observability warnings again)."""
    return _plan(system, preset=preset, R=R, Q=Q, seed=seed, out=out, device=device,
                 compare_R=compare_R, spec=spec, test_input=test_input, jobs=jobs, warn=warn)


def _check_jobs(jobs, spec) -> None:
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    if jobs > 1 and not isinstance(spec, str):
        raise ConfigError("jobs > 1 needs the system as a name or 'module:function' string "
                          "(each worker builds it itself), not a SymbolicSystem object")


def evaluate(out, *, device: str = "cpu", progress: bool = True, system=None,
             engine: str = "auto") -> dict:
    """Re-run only the evaluation from the models saved by :func:`run` in ``out``.

    ``engine``: ``"auto"`` (as :func:`run` does) simulates the KKL observers, ``ekf``,
    ``ukf`` and ``ekf_ct`` through compiled C steps where CasADi's JIT finds a compiler
    (:func:`~kkl_casadi.torch_to_casadi.rollout.compile_observers`) and every other observer in
    torch; ``"torch"`` simulates every one in torch.  ``metrics.json["evaluation"]
    ["protocol"]["engine"]`` records which one ran each.

    Refused before anything is written: a folder without run.json, a system whose model is
    not the one the run was trained for, and a folder whose checkpoints do not match its
    run.json (:func:`check_run_folder`), each naming both sides, and an unknown engine."""
    resolve_device(device)
    if engine not in ENGINES:
        raise ConfigError(f"engine must be one of {', '.join(map(repr, ENGINES))}, got "
                          f"{engine!r}")
    out = Path(out)
    if not out.is_dir() or not (out / "run.json").is_file():
        raise CheckpointError(f"{out} holds no run.json: run `kkl-casadi run` first")
    cfg = read_run_json(out)
    spec = cfg.get("system")
    if system is None:
        if spec is None:
            raise ConfigError("the run was made from a SymbolicSystem object; pass system=")
        system = get_system(spec)
    if system.fingerprint != cfg.get("fingerprint"):
        raise CheckpointError(_another_model(out, cfg, system, spec))
    check_run_folder(out, cfg)
    check_output_dir(out, flag="run folder")
    missing = [k for k in ("preset", "seed", "Q", "R") if k not in cfg]
    if missing:
        raise CheckpointError(f"{out}/run.json records no {', '.join(missing)}: it was not "
                              "written by `kkl-casadi run`; rerun that into the folder")
    Qm, Rm = np.asarray(cfg["Q"]), np.asarray(cfg["R"])
    variants = run_variants(system)
    not_trained = {}
    if REGRESS in variants and not observer_path(out / "stage2", REGRESS).is_file():
        variants.remove(REGRESS)
        rec = stage2_json_path(out / "stage2", REGRESS)
        why = None
        if rec.is_file():       # the run found nothing to fit
            with contextlib.suppress(OSError, ValueError, AttributeError):
                why = json.loads(rec.read_text()).get("not_trained")
        if why is None:         # a run made before kkl_regress was part of runs
            why = (f"{REGRESS} not fitted: the run was made before runs fitted it; rerun its "
                   "`kkl-casadi run` command into the folder to fit it")
            log.warning("%s: %s (evaluated without it)", out, why)
        not_trained[REGRESS] = why
    info, kkl = _load_all(system, out, variants, device)
    s1 = _metrics_file(out / "stage1" / "stage1.json")
    s2 = {n: _metrics_file(stage2_json_path(out / "stage2", n)) for n in variants}
    extra = {}
    if cfg.get("compare_R") and (out / "compare_R").is_dir():
        R2 = comparison_weight(Rm)
        info2, kkl2 = _load_all(system, out / "compare_R", list(COMPARE[cfg["preset"]]),
                                device)
        extra = {"R": R2, "observers": kkl2, "info": info2}
    signal = (signal_from_dict(cfg["input"]) if cfg.get("input")
              else _test_input(system, None))
    metrics = _evaluate(system, spec, cfg["preset"], cfg["seed"], Qm, Rm, info, kkl, s1, s2,
                        extra, out, device, progress, None, signal, engine,
                        not_trained=not_trained)
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def _metrics_file(path: Path) -> dict:
    """A training's metrics file (stage1.json, stage2_<variant>.json) of a run folder."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no {path.name} in {path.parent}: that training did not "
                              "finish; rerun the `kkl-casadi run` command of this folder to "
                              "complete it") from None
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{path} is unreadable ({exc}); rerun the `kkl-casadi run` "
                              "command of this folder to write it again") from exc


def _another_model(out, cfg: dict, system, spec) -> str:
    """The refusal of a run folder trained for another model than ``system``, naming both."""
    was, now = cfg.get("system_name"), system.name
    given = f"{spec!r} builds" if spec else "the system given is"
    if was != now:
        what = f"system {was!r} (fingerprint {cfg.get('fingerprint')}), but {given} {now!r}"
    else:
        what = (f"{was!r} with fingerprint {cfg.get('fingerprint')}, but {given} it with "
                f"fingerprint {system.fingerprint} (its f, h, domain or options changed since)")
    return (f"{out} was trained for another model of the system: its run.json records {what}; "
            "restore the system's definition, or run it again into another --out")


def _test_input(system, test_input):
    """The evaluation's input signal: ``test_input`` (a signal or its command-line form), the
    system's own, or ``Multisine()``; None for an autonomous system."""
    if not getattr(system, "nu", 0):
        if test_input is not None:
            raise ConfigError(f"{system.name} has no inputs; drop --input")
        return None
    if isinstance(test_input, str):
        test_input = parse_input(test_input)
    if test_input is not None and not callable(getattr(test_input, "sample", None)):
        raise ConfigError(f"test_input must be a signal with sample(...) or its "
                          f"command-line form, got {test_input!r}")
    signal = test_input or default_signal(system)
    # refused now (a value outside input_domain, a wrong length), not after the training
    check_input(system, signal.sample(system, 2, 100, 0.01, seed=0), 2, 100)
    return signal


def _evaluate(*args, **kwargs) -> dict:
    """The evaluation of a run, on :data:`TRAIN_THREADS` torch threads: its tensors are a few
    hundred trajectories of a few states, too small for intra-op threads to help, and threads
    that wait on each other cost the most when other processes share the cores (the workers of
    a sweep); a fixed count also keeps the numbers independent of the machine."""
    with torch_threads(TRAIN_THREADS):
        return _evaluate_run(*args, **kwargs)


def _evaluate_run(system, spec, preset, seed, Qm, Rm, info, kkl, s1, s2, extra, out: Path,
                  device, progress, observability=None, signal=None,
                  engine: str = "auto", not_trained: dict | None = None) -> dict:
    from ..evaluation.figures import SMOKE_NOTE, figures_from_evaluation
    from ..evaluation.metrics import evaluate_observers, observed_contraction
    from ..evaluation.report import write_report
    from ..evaluation.yardstick import compare_with_yardstick
    from ..torch_to_casadi.rollout import compile_observers
    observers = dict(kkl)
    observers.update(_baselines(system, info, Qm, Rm))
    if extra:  # §6.3: the same observer trained with the other R, on the same data
        for name, obs in extra["observers"].items():
            observers[compare_name(extra["R"], name)] = obs
        # ... and the optimal-filter references with that R, to tell whether a lower R helps
        # on Test W at all (a property of the protocol) or only our learned observer does not
        refs = _baselines(system, extra["info"], Qm, extra["R"])
        for name in ("pgain", "ekf"):
            observers[compare_name(extra["R"], name)] = refs[name]
    # the rollouts as compiled C where a translation exists (the same steps in float64,
    # torch_to_casadi.rollout), the others in torch
    if engine == "auto":
        observers, engines = compile_observers(observers, device=device)
    else:
        engines = dict.fromkeys(observers, "torch")
    selection = _select_on_validation(system, {n: observers[n] for n in kkl}, seed, signal,
                                      device, EVAL[preset]["n_traj"])
    ev = evaluate_observers(system, observers, test=TESTS, seed=seed, u=signal,
                            device=device, progress=progress, **EVAL[preset])
    ev.block["protocol"]["engine"] = engines
    compared = None
    if extra:  # Figs 3–4: the first COMPARE observer with R and with the other R, Test W
        name = next(iter(extra["observers"]))
        compared = {_r_label(Rm): name, _r_label(extra["R"]): compare_name(extra["R"], name)}
    figs = figures_from_evaluation(ev, out, system_name=system.name,
                                   trajectory_observers=["kkl_opt_latent", "kkl_opt", "ekf"],
                                   note=SMOKE_NOTE if preset == "smoke" else None,
                                   weight_comparison=compared, weight_test="W")
    block = dict(ev.block)
    block["selection"] = selection
    block["yardstick"] = compare_with_yardstick(ev)
    # contraction of the learned latent dynamics observed along trajectories
    runM = ev.runs["M"]
    block["contraction"] = _contraction(kkl["kkl_opt"], runM.plant.y, runM,
                                        observed_contraction, observers["kkl_opt"])
    stage2 = dict(s2["kkl_opt"])
    stage2["variants"] = {n: b for n, b in s2.items() if "not_trained" not in b}
    why = dict(not_trained or {})
    why.update({n: b["not_trained"] for n, b in s2.items() if "not_trained" in b})
    if regress_skipped(system):
        why[REGRESS] = regress_skipped(system)
    if why:
        stage2["not_trained"] = why
    metrics = {"system": system.name, "system_spec": spec, "preset": preset, "seed": seed,
               "protocol_version": PROTOCOL_VERSION,
               "Q": Qm, "R": Rm, "versions": _versions(), "stage1": s1, "stage2": stage2,
               "evaluation": block, "figures": [p.name for p in figs],
               "figure_trajectories": figs.trajectories}
    if observability is None:
        observability = system.check_observability().to_dict()
    metrics["observability"] = observability
    atomic_write_text(out / "report.md", write_report(metrics))
    return metrics


def _contraction(obs, y, run, observed_contraction, rollout=None) -> dict:
    """Two latent trajectories (z₀ = T̂(x̂₀) and z₀ = T̂(x₀)) driven by the same y, through
    ``rollout`` (``obs`` itself or its compiled form)."""
    with torch.no_grad():
        za = obs.model.T(run.xhat0.to(obs.dtype))
        zb = obs.model.T(run.plant.x[:, 0].to(obs.dtype))
    res = observed_contraction(rollout or obs, y, za, zb, run.plant.dt, u=run.plant.u)
    res.pop("d", None)
    return res
