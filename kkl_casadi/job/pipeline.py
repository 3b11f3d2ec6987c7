"""The main job: stage 1 → stage 2 (+ baselines) → evaluation → metrics, figures, report.

``run(system, preset=..., R=..., seed=..., out=...)`` is what ``kkl-casadi run`` calls;
``evaluate(out)`` re-runs only the evaluation from the saved models.  Every stage checkpoints
into ``out`` and resumes from it; every file is written atomically.

Layout of ``out``::

    run.json                    what was asked (system spec, preset, Q, R, seed): used by evaluate
    stage1/                     info_inv.pt, stage1.json            (main R)
    stage2/                     observer_<variant>.pt, stage2_<variant>.json
    compare_R/stage1, stage2    the COMPARE observers trained with the other R (Figs 3–4, §6.3)
    metrics.json                every metric (schema in docs/design.md)
    report.md                   the metrics with what they mean (evaluation/report.py)
    *.png                       figures
"""

from __future__ import annotations

import json
import logging
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .._version import __version__
from ..storage import atomic_write_json, atomic_write_text
from ..device import resolve_device, torch_threads
from ..errors import CheckpointError, ConfigError
from ..kkl.checkpoint import stage2_json_path
from ..options import VARIANTS
from ..evaluation.inputs import check_input, default_signal, parse_input, signal_from_dict
from ..seeding import check_seed
from ..systems import get_system
from ..weights import plant_weights, same_weight

log = logging.getLogger(__name__)

#: evaluation budget per preset (the protocol's dt and horizon are fixed; only the number of
#: Monte-Carlo trajectories changes for the smoke test)
EVAL = {"smoke": dict(n_traj=6), "quick": dict(n_traj=100), "paper": dict(n_traj=100)}
#: the tests of a run: the protocol's M and W, and N (Test M without its noise: the bias)
TESTS = ("M", "W", "N")
#: torch CPU threads of every training of a run, in this process and in the workers of
#: ``jobs > 1`` alike: the result of a training depends on the thread count (reduction order),
#: so a fixed count gives the same numbers for a seed on any machine and any ``jobs``; the
#: evaluation runs on it too
TRAIN_THREADS = 1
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


def _out_dir(out, system_name: str, preset: str) -> Path:
    out = Path(out) if out is not None else Path("runs") / f"{system_name}_{preset}"
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is a file; give a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def comparison_weight(R: np.ndarray) -> np.ndarray:
    """The weight the paper compares with (§6.3): R = 1 ↔ R = 10⁻²."""
    return R * 1e-2 if np.allclose(R, np.eye(len(R))) else np.eye(len(R))


def compare_name(R: np.ndarray, observer: str = "kkl_opt") -> str:
    """Metrics key of ``observer`` (kkl_opt, or the pgain / ekf references) run with the
    comparison weight R."""
    return observer + "_R" + (f"{R[0, 0]:g}" if np.allclose(R, R[0, 0] * np.eye(len(R)))
                              else "other")


def _r_label(R: np.ndarray) -> str:
    if np.allclose(R, R[0, 0] * np.eye(len(R))):
        return f"R = {R[0, 0]:g}"
    return "R = " + np.array2string(R, precision=3)


def _train_all(system, Q, R, preset, seed, out: Path, device, progress, variants):
    from ..kkl import train_observer
    from ..riccati import train_info_inv
    with torch_threads(TRAIN_THREADS):
        info, s1 = train_info_inv(system, Q, R, preset=preset, seed=seed, out=out / "stage1",
                              device=device, progress=progress)
        observers, s2 = {}, {}
        for name in variants:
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
    from ..evaluation.baselines import EKF, OpenLoop, PGain
    return {"pgain": PGain(system, info, R), "ekf": EKF(system, Q, R),
            "open_loop": OpenLoop(system)}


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
    """
    if preset not in EVAL:
        raise ConfigError(f"unknown preset {preset!r}; choose from {sorted(EVAL)}")
    resolve_device(device)
    seed = check_seed(seed)
    spec = spec if spec is not None else (system if isinstance(system, str) else None)
    system = get_system(system)
    Qm, Rm = plant_weights(system, Q, R)
    obs_check = system.check_observability()   # refuses y ⟂ x and unobservable systems
    for w in obs_check.warnings:
        log.warning("%s: %s", system.name, w)
    signal = _test_input(system, test_input)
    _check_jobs(jobs, spec)
    record = {"system": spec, "system_name": system.name, "fingerprint": system.fingerprint,
              "preset": preset, "seed": seed, "Q": Qm.tolist(), "R": Rm.tolist(),
              "compare_R": compare_R}
    if signal is not None:
        record["input"] = signal.to_dict()
    _check_run_dir(out, record)  # a refused run changes nothing on disk
    out = _out_dir(out, system.name, preset)
    atomic_write_json(out / "run.json", record)
    t0 = time.perf_counter()
    log.info("run %s preset=%s seed=%d -> %s", system.name, preset, seed, out)
    R2 = comparison_weight(Rm) if compare_R else None
    if jobs > 1:  # the trainings in worker processes; the calls below then resume from them
        from .parallel import train_parallel
        branches = {"R": {"Q": Qm, "R": Rm, "out": out, "variants": list(VARIANTS)}}
        if compare_R:
            branches["compare_R"] = {"Q": Qm, "R": R2, "out": out / "compare_R",
                                     "variants": list(COMPARE[preset])}
        train_parallel(spec, branches, preset=preset, seed=seed, device=device, jobs=jobs,
                       threads=TRAIN_THREADS, progress=progress)
    info, s1, kkl, s2 = _train_all(system, Qm, Rm, preset, seed, out, device, progress,
                                   list(VARIANTS))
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


def _check_jobs(jobs, spec) -> None:
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    if jobs > 1 and not isinstance(spec, str):
        raise ConfigError("jobs > 1 needs the system as a name or 'module:function' string "
                          "(each worker builds it itself), not a SymbolicSystem object")


def _check_run_dir(out, record: dict) -> None:
    """Refuse a run into a directory whose ``run.json`` was written for another system, preset,
    seed, Q or R (its checkpoints would be refused later, after files had changed)."""
    if out is None or not (Path(out) / "run.json").is_file():
        return
    try:
        old = json.loads((Path(out) / "run.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{out}/run.json is unreadable ({exc}); choose another --out or "
                              "delete the directory") from exc
    for key in ("fingerprint", "preset", "seed", "Q", "R"):
        a, b = old.get(key), record[key]
        if key in ("Q", "R") and same_weight(a, np.asarray(b)) or a == b:
            continue
        if key == "fingerprint":
            key, a, b = "system", old.get("system_name"), record["system_name"]
        raise CheckpointError(f"{out} holds a run made for {key} = {a}, not {b}; choose "
                              "another --out or delete that directory")


def evaluate(out, *, device: str = "cpu", progress: bool = True, system=None) -> dict:
    """Re-run only the evaluation from the models saved by :func:`run` in ``out``."""
    resolve_device(device)
    out = Path(out)
    if not (out / "run.json").is_file():
        raise CheckpointError(f"{out} holds no run.json: run `kkl-casadi run` first")
    cfg = json.loads((out / "run.json").read_text())
    spec = cfg["system"]
    if system is None:
        if spec is None:
            raise ConfigError("the run was made from a SymbolicSystem object; pass system=")
        system = get_system(spec)
    if system.fingerprint != cfg["fingerprint"]:
        raise CheckpointError(f"{out} was trained for another model of {system.name} "
                              "(fingerprint mismatch)")
    Qm, Rm = np.asarray(cfg["Q"]), np.asarray(cfg["R"])
    info, kkl = _load_all(system, out, list(VARIANTS), device)
    s1 = json.loads((out / "stage1" / "stage1.json").read_text())
    s2 = {n: json.loads(stage2_json_path(out / "stage2", n).read_text()) for n in VARIANTS}
    extra = {}
    if cfg.get("compare_R") and (out / "compare_R").is_dir():
        R2 = comparison_weight(Rm)
        info2, kkl2 = _load_all(system, out / "compare_R", list(COMPARE[cfg["preset"]]),
                                device)
        extra = {"R": R2, "observers": kkl2, "info": info2}
    signal = (signal_from_dict(cfg["input"]) if cfg.get("input")
              else _test_input(system, None))
    metrics = _evaluate(system, spec, cfg["preset"], cfg["seed"], Qm, Rm, info, kkl, s1, s2,
                        extra, out, device, progress, None, signal)
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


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
                  device, progress, observability=None, signal=None) -> dict:
    from ..evaluation.figures import (figures_from_evaluation, pick_far_trajectory,
                                      plot_weight_comparison)
    from ..evaluation.metrics import evaluate_observers, observed_contraction
    from ..evaluation.report import write_report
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
    ev = evaluate_observers(system, observers, test=TESTS, seed=seed, u=signal,
                            device=device, progress=progress, **EVAL[preset])
    figs = figures_from_evaluation(ev, out, system_name=system.name,
                                   trajectory_observers=["kkl_opt_latent", "kkl_opt", "ekf"])
    block = dict(ev.block)
    # contraction of the learned latent dynamics observed along trajectories
    runM = ev.runs["M"]
    block["contraction"] = _contraction(kkl["kkl_opt"], runM.plant.y, runM,
                                        observed_contraction)
    if extra:
        figs.append(_weight_figure(system, Rm, extra, seed, out, plot_weight_comparison,
                                   pick_far_trajectory, kkl, device, signal))
    stage2 = dict(s2["kkl_opt"])
    stage2["variants"] = s2
    metrics = {"system": system.name, "system_spec": spec, "preset": preset, "seed": seed,
               "Q": Qm, "R": Rm, "versions": _versions(), "stage1": s1, "stage2": stage2,
               "evaluation": block, "figures": [p.name for p in figs]}
    if observability is None:
        observability = system.check_observability().to_dict()
    metrics["observability"] = observability
    atomic_write_text(out / "report.md", write_report(metrics))
    return metrics


def _contraction(obs, y, run, observed_contraction) -> dict:
    """Two latent trajectories (z₀ = T̂(x̂₀) and z₀ = T̂(x₀)) driven by the same y."""
    with torch.no_grad():
        za = obs.model.T(run.xhat0.to(obs.dtype))
        zb = obs.model.T(run.plant.x[:, 0].to(obs.dtype))
    res = observed_contraction(obs, y, za, zb, run.plant.dt, u=run.plant.u)
    res.pop("d", None)
    return res


def _weight_figure(system, Rm, extra, seed, out, plot_weight_comparison, pick_far, kkl,
                   device, signal=None):
    """Figs 3–4: the first :data:`COMPARE` observer trained with R and with the other R, under
    Test W."""
    from ..evaluation.plant import draw_initial_states, input_seed, n_steps_for, simulate_plant
    x0, xhat0 = draw_initial_states(system, 8, seed + 1, device=device)
    u = None
    if signal is not None:  # the evaluation's input, drawn from this figure's seed
        u = signal.sample(system, 8, n_steps_for(0.01, 30.0), 0.01, seed=input_seed(seed + 1),
                          dtype=x0.dtype, device=x0.device)
    plant = simulate_plant(system, x0, "W", seed=seed + 1, u=u)
    y = plant.y
    idx = pick_far(x0, xhat0, ~plant.left_domain)
    name = next(iter(extra["observers"]))
    panels = {}
    for label, obs in [(_r_label(Rm), kkl[name]), (_r_label(extra["R"]),
                                                   extra["observers"][name])]:
        with torch.no_grad():
            xh = (obs.simulate(y, xhat0, plant.dt) if u is None
                  else obs.simulate(y, xhat0, plant.dt, u=plant.u))
        panels[label] = {"t": plant.t, "x": plant.x, "xhat": {name: xh}, "y": plant.y}
    path = out / "weights_R_comparison_W.png"
    return plot_weight_comparison(path, panels, index=idx,
                                  title=f"{system.name}: {name} trained with two R, Test W")
