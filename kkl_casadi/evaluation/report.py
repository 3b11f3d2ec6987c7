"""``report.md`` of a run: the numbers of ``metrics.json`` with what they mean.

:func:`write_report` renders the metrics dict written by :func:`kkl_casadi.job.pipeline.run`
as Markdown that a reader can follow without the source: how the observers were tested (the
protocol, read from ``metrics["evaluation"]["protocol"]``), what every column and special value
means (``inf`` convergence time, ``diverged``, the bootstrap interval), what every observer is,
the stage-1 / stage-2 training diagnostics, and what every file of the run directory holds.  A
smoke-preset report opens with a banner saying its models are untrained.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..errors import DataError

__all__ = ["BASELINES", "OBSERVERS", "SMOKE_BANNER", "describe_observer", "write_report"]

#: built-in observers: name -> (kind, one-line meaning)
OBSERVERS: dict[str, tuple[str, str]] = {
    "kkl_opt": ("learned", "KKL observer with contracting NodeREN latent dynamics, trained on "
                           "ℓ_pde + ℓ_inv + ℓ_opt (ℓ_opt pulls its local gain towards the optimal "
                           "gain P̂⁻¹CᵀR⁻¹ of stage 1): the paper's method"),
    "kkl_opt_latent": ("learned", "as kkl_opt, with the full latent-gain form of ℓ_opt, which also "
                                  "constrains the directions transversal to the manifold T̂(X)"),
    "kkl_contract": ("learned", "as kkl_opt but trained without ℓ_opt (ℓ_pde + ℓ_inv only): the "
                                "ablation that isolates what ℓ_opt contributes"),
    "kkl_heuristic": ("learned", "fixed Hurwitz linear latent dynamics ż = Dz + Fy (D from chosen "
                                 "poles); only T̂ and τ̂ are trained, on ℓ_pde + ℓ_inv"),
    "pgain": ("baseline", "x̂' = f(x̂) + P̂⁻¹(x̂)C(x̂)ᵀR⁻¹(y − h(x̂)): the stage-1 P̂⁻¹ used "
                          "directly as the gain, no KKL map"),
    "ekf": ("baseline", "sampled-data extended Kalman filter with the same Q and R "
                        "(Q_d = Q·dt, R_d = R/dt), covariance S(0) = I: at each sample the "
                        "update with y_k, then the RK4 prediction with its Jacobian"),
    "ukf": ("baseline", "sampled-data unscented Kalman filter with the same Q, R and S(0) as "
                        "the EKF"),
    "ekf_ct": ("baseline", "continuous-time (Kalman–Bucy) extended Kalman filter with the same "
                           "Q, R and S(0) = I, y linear between samples"),
    "kkl_regress": ("learned", "fixed linear filters ż = Fz + Gy, T̂ and τ̂ regressed on "
                               "simulated trajectories"),
    "open_loop": ("baseline", "x̂' = f(x̂): the model alone, ignoring y; any observer should "
                              "beat it"),
}
#: the reference observers the learned ``kkl_*`` observers are compared with
BASELINES = ("ekf", "ukf", "ekf_ct", "pgain", "open_loop")
#: first line under the title of a smoke-preset report
SMOKE_BANNER = ("> **Smoke preset: the models are untrained (a plumbing check); the numbers "
                "below mean nothing.**")

# metrics key of an observer run with the comparison weight R (pipeline.compare_name)
_COMPARE = re.compile(r"^(kkl_opt_latent|kkl_opt|pgain|ekf)_R(.+)$")

#: why a one-trajectory figure shows the trajectory it shows
_WHY_TRAJECTORY = ("the one with the farthest initial guess among those that stay in the "
                   "domain")

_FIGURES = [
    (re.compile(r"^trajectory_(\w+)\.png$"),
     "one Test {0} trajectory (" + _WHY_TRAJECTORY + "; its index is in the figure's title): "
     "true states, estimates and measured outputs"),
    (re.compile(r"^error_norm_(\w+)\.png$"),
     "Test {0}: error |x̂ − x| against time for every observer, median and inter-quartile band "
     "over the trajectories"),
    (re.compile(r"^rmse_bars\.png$"),
     "RMSE of every observer in every test, with the bootstrap interval"),
    (re.compile(r"^weights_R_comparison_(\w+)\.png$"),
     "the best learned variant trained with the two weights R, on one Test {0} trajectory "
     "(its index is in the figure's title)"),
]


def _figure_text(fig: str, shown: Mapping) -> str:
    """What the figure file ``fig`` shows; ``shown`` is metrics["figure_trajectories"]
    (file name -> {"test", "index", "n_traj"}), naming the trajectory of each one-trajectory
    figure, where the run recorded it."""
    t = shown.get(fig) if isinstance(shown, Mapping) else None
    hit = re.match(r"^(trajectory|weights_R_comparison)_(\w+)\.png$", fig)
    if hit and isinstance(t, Mapping) and "index" in t:
        test, i, n = t.get("test", hit[2]), t["index"], t.get("n_traj")
        which = f"Test {test} trajectory {i}" + (f" (of 0–{n - 1})" if n else "")
        if hit[1] == "trajectory":
            return (f"{which}, {_WHY_TRAJECTORY}: true states, estimates and measured "
                    "outputs")
        twin = shown.get(f"trajectory_{test}.png")
        same = (isinstance(twin, Mapping) and twin.get("index") == i
                and twin.get("test", test) == test)
        return ("the best learned variant trained with the two weights R, on " + which
                + (f", the same trajectory as `trajectory_{test}.png`" if same else ""))
    for pattern, desc in _FIGURES:
        hit = pattern.match(fig)
        if hit:
            return desc.format(*hit.groups())
    return "figure"


def describe_observer(name: str) -> tuple[str, str]:
    """Kind (``"learned"``, ``"baseline"`` or ``"other"``) and one-line meaning of an observer.

    Names built by the weight comparison (``kkl_opt_latent_R0.01``, ``pgain_R0.01``, ...)
    are described as the base observer run with that R.
    """
    if name in OBSERVERS:
        return OBSERVERS[name]
    m = _COMPARE.match(name)
    if m:
        base, label = m.groups()
        kind, text = OBSERVERS[base]
        weight = "the comparison weight R" if label == "other" else f"R = {label}"
        how = "trained (stages 1 and 2) with" if base.startswith("kkl_") else "run with"
        if base == "pgain":
            how = "run with the stage-1 P̂⁻¹ trained with"
        return kind, f"{base} {how} {weight} instead of the run's R (weight comparison)"
    if name.startswith("kkl_"):
        return "learned", "a learned KKL observer that is not one of the built-in variants"
    return "other", "not a built-in observer of kkl-casadi"


def _num(v: Any, nd: int = 4) -> str:
    """A metric value; ``None`` (JSON's NaN/inf) and non-finite floats read ``inf``."""
    if v is None:
        return "inf"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return f"{v:.{nd}g}"
    return str(v)


def _opt(block: Mapping, key: str, nd: int = 4) -> str:
    """``_num`` of ``block[key]``, or ``—`` when the key is absent."""
    return _num(block[key], nd) if key in block else "—"


def _input_line(desc: dict) -> str:
    """The protocol's known input, in words."""
    if desc.get("kind") == "multisine":
        freqs = ", ".join(_num(f) for f in desc.get("freqs", []))
        return ("**Known input**: plant and every observer are driven by the same multisine "
                f"u(t) = c + r Σ a_k sin(2π f_k t + φ_k) / Σ a_k with f = {freqs} Hz, r = "
                f"{_num(desc.get('fill'))} × the half-width of input_domain, phases per "
                f"trajectory and channel from the input stream of seed {desc.get('seed')}; "
                "u_k is held over each step [t_k, t_{k+1}] (a zero-order-hold actuator).")
    if desc.get("kind") == "constant":
        vals = ", ".join(_num(v) for v in desc.get("value", []))
        return (f"**Known input**: plant and every observer are driven by the same constant "
                f"input u = ({vals}).")
    return (f"**Known input**: plant and every observer are driven by the same given signal "
            f"({desc.get('kind')}, shape {desc.get('shape')}), held over each step.")


def _noise(spec: Mapping) -> str:
    sv, sw = float(spec.get("sigma_v", 0.0)), float(spec.get("sigma_w", 0.0))
    parts = []
    if sv:
        parts.append(f"measurement noise σ_v = {sv:g} (y_k = h(x(t_k)) + v_k, "
                     f"v_k ~ N(0, σ_v² I) i.i.d.)")
    else:
        parts.append("no measurement noise")
    if sw:
        parts.append(f"process noise σ_w = {sw:g} (w_k ~ N(0, σ_w² I) held over each step "
                     "and added to the drift)")
    else:
        parts.append("no process noise")
    return "; ".join(parts)


def _short_noise(spec: Mapping) -> str:
    sv, sw = float(spec.get("sigma_v", 0.0)), float(spec.get("sigma_w", 0.0))
    parts = ([f"σ_v = {sv:g}"] if sv else []) + ([f"σ_w = {sw:g}"] if sw else [])
    return ", ".join(parts) or "noise-free"


def _engine_line(engine: Mapping[str, str]) -> str:
    """Which observers ran as compiled C steps and which in torch (the same numbers)."""
    c = [f"`{n}`" for n, e in engine.items() if e == "casadi"]
    t = [f"`{n}`" for n, e in engine.items() if e != "casadi"]
    if not c:
        return "Every observer was simulated in torch."
    return (f"Simulated as compiled C steps (CasADi, float64; the torch observers' numbers to "
            f"rounding, float32 rounding for a float32 network): {', '.join(c)}; in torch: "
            f"{', '.join(t) or 'none'}.")


def _protocol(ev: Mapping) -> list[str]:
    p = ev["protocol"]
    # the trajectories scored: all those drawn, less any whose plant state became non-finite
    n, lo_hi = p.get("n_traj_scored", p.get("n_traj")), p.get("t_window", [None, None])
    thr, bound = p.get("conv_threshold"), p.get("div_bound")
    boot = p.get("bootstrap", {})
    level = boot.get("level")
    pct = f"{100 * level:g} %" if level is not None else "the"
    tests = p.get("tests", {})
    left = p.get("left_domain", {})
    lines = ["## How the observers were tested", "",
             f"Every observer runs on the same {n} plant trajectories per test (dt = "
             f"{_num(p.get('dt'))} s, horizon {_num(p.get('horizon'))} s, evaluation seed "
             f"{p.get('seed')}) and starts from the same initial guess x̂0 on each. "
             f"Initial states: {p.get('x0', 'not recorded')}. "
             f"Integration: {p.get('integrator', 'not recorded')}.", ""]
    if p.get("engine"):
        lines += [_engine_line(p["engine"]), ""]
    if p.get("input"):
        lines += [_input_line(p["input"]), ""]
    for name in sorted(tests, key=lambda t: ({"M": 0, "W": 1}.get(t, 2), t)):
        lines.append(f"- **Test {name}**: {_noise(tests[name])}.")
    if p.get("plant_nonfinite"):
        lines.append(f"- Of the {p.get('n_traj')} plant trajectories drawn, those whose state "
                     "became non-finite give no truth to score against and are left out of "
                     "every test (the same initial states in each): "
                     + ", ".join(f"Test {k}: {v}" for k, v in p["plant_nonfinite"].items())
                     + f"; {n} scored.")
    if left:
        # the same words as the warning of evaluation.plant.simulate_plant, over the same
        # trajectories (the n of every test)
        lines.append("- Plant trajectories that left the domain (still scored): "
                     + ", ".join(f"Test {k}: {v} of {n}" for k, v in left.items())
                     + " (the domain: the system's `domain` box, on which the models were "
                       "trained).")
    lines += [
        "",
        "Columns of the result tables:",
        "",
        f"- **RMSE** = sqrt(mean over the {n} trajectories and over the samples with "
        f"t ∈ [{_num(lo_hi[0])}, {_num(lo_hi[1])}] s of |x̂ − x|²). It is `inf` when an "
        "estimate is not finite; the number in parentheses is then the RMSE over the "
        "trajectories that did not diverge.",
        f"- **{pct} CI**: percentile bootstrap over trajectories — the {n} per-trajectory "
        f"window errors are resampled with replacement {boot.get('n_boot')} times and the RMSE "
        "recomputed. It covers the Monte-Carlo spread of this evaluation (which initial states "
        "and noise draws were used), not the randomness of training: another training seed "
        "gives other models.",
        f"- **conv. time**: median over trajectories of the first time after which "
        f"|x̂ − x| < {_num(thr)} holds until the end of the horizon. `inf` means the error "
        f"never stays below the threshold {_num(thr)}: for at least half of the trajectories it "
        "is still above it at the end (or not finite).",
        "- **settled**: number of trajectories whose error does stay below the threshold.",
        f"- **diverged**: number of trajectories whose estimate x̂ became non-finite or "
        f"left |x̂| ≤ {_num(bound)} at some sample.",
        ""]
    return lines


def _test_names(ev: Mapping) -> list[str]:
    """The tests of an evaluation block (``M``, ``W`` first), without its other entries."""
    names = [t for t in ev if t not in ("protocol", "contraction", "selection", "yardstick")
             and isinstance(ev[t], Mapping)]
    return sorted(names, key=lambda t: ({"M": 0, "W": 1}.get(t, 2), names.index(t)))


def _is_inf(v: Any) -> bool:
    """An RMSE or time that is infinite (``None`` where it was read back from JSON)."""
    return v is None or (isinstance(v, (float, np.floating)) and math.isinf(v))


def _results(ev: Mapping) -> list[str]:
    tests = ev["protocol"].get("tests", {})
    level = ev["protocol"].get("bootstrap", {}).get("level")
    ci = f"{100 * level:g} % CI" if level is not None else "CI"
    lines = ["## Results", ""]
    for test in _test_names(ev):
        lines += [f"### Test {test} ({_short_noise(tests.get(test, {}))})", "",
                  f"| observer | kind | RMSE | {ci} | conv. time (s) | settled | diverged |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in ev[test].items():
            kind = describe_observer(name)[0]
            rmse = _opt(r, "rmse")
            if "rmse" in r and _is_inf(r["rmse"]) and r.get("rmse_finite") is not None:
                rmse += f" ({_num(r['rmse_finite'])})"
            ci_v = r.get("rmse_ci")
            ci_s = f"[{_num(ci_v[0], 3)}, {_num(ci_v[1], 3)}]" if ci_v else "—"
            settled = (f"{r['converged']} of {r['n_traj']}" if "converged" in r
                       and "n_traj" in r else "—")
            lines.append(f"| {name} | {kind} | {rmse} | {ci_s} | "
                         f"{_opt(r, 'conv_time_median', 3)} | {settled} | "
                         f"{r.get('diverged', '—')} |")
        lines.append("")
    return lines


def _yardstick(ev: Mapping) -> list[str]:
    """The chosen observer against the yardstick of each test."""
    ys, sel = ev.get("yardstick"), ev.get("selection") or {}
    if not ys:
        return []
    chosen = sel.get("chosen")
    lines = ["## Against the yardstick", "",
             "The yardstick of a test is the lowest RMSE among the filters given the same Q, R "
             "and S₀ (`ekf`, `ukf`, `ekf_ct`). The learned observer to deploy was chosen "
             f"before the test by the rule \"{sel.get('rule', 'lowest Test-M RMSE')}\", on "
             f"{sel.get('n_traj', '?')} validation trajectories: **{chosen or 'none'}** "
             "(what `kkl-casadi export RUN_DIR` exports without --variant). "
             "Test N has no noise, so its yardstick is the integrators' error alone: read "
             "its ratio against the observers' own RMSE.", "",
             "| test | yardstick | its RMSE | chosen / yardstick | same, where both converge "
             "(trajectories) | chosen diverged | yardstick diverged |",
             "|---|---|---|---|---|---|---|"]
    for test in _test_names(ev):
        y = ys.get(test)
        if not y:
            continue
        r = (y.get("ratios") or {}).get(chosen) or {}
        lines.append(f"| {test} | {y['observer']} | {_num(y.get('rmse'))} | "
                     f"{_num(r.get('ratio'), 3)} | {_num(r.get('ratio_both'), 3)} "
                     f"({r.get('n_both', '—')}) | {r.get('diverged', '—')} | "
                     f"{y.get('diverged', '—')} |")
    return lines + [""]


def _observers(names: list[str]) -> list[str]:
    lines = ["## Observers", "",
             "Learned observers are the `kkl_*` ones (stage 2, on the stage-1 P̂⁻¹); the "
             f"baselines are {', '.join(f'`{b}`' for b in BASELINES)}.", ""]
    for name in names:
        kind, text = describe_observer(name)
        lines.append(f"- `{name}` ({kind}): {text}.")
    return lines + [""]


def _stages(m: Mapping) -> list[str]:
    s1, s2 = m.get("stage1", {}), m.get("stage2", {})
    lines = ["## Stage 1: the inverse information matrix P̂⁻¹", "",
             f"- PDRE residual MSE (mean squared residual of the Riccati PDE that P̂⁻¹ solves, "
             f"lower is better): {_opt(s1, 'pdre_residual_mse')}"]
    if s1.get("pdre_residual_rel_traj") is not None:
        lines.append("- the same relative to ‖Q‖², on held-out samples of the domain / on states "
                     "along the plant's noise-free trajectories from the initial box (where the "
                     f"observers run): {_opt(s1, 'pdre_residual_rel')} / "
                     f"{_num(s1['pdre_residual_rel_traj'])}")
    lines += ["- smallest eigenvalue of P̂⁻¹ over the domain (must be > 0): "
              f"{_opt(s1, 'lambda_min_pinv')}"]
    if s1.get("equilibrium_are_rel_err") is not None:
        lines.append("- relative error of P̂⁻¹ at the equilibrium against the algebraic Riccati "
                     f"solution there: {_num(s1['equilibrium_are_rel_err'])}")
    elif "equilibrium_are_rel_err" in s1:
        lines.append("- no check against the algebraic Riccati equation at an equilibrium: "
                     + (s1.get("equilibrium_note") or "no detectable equilibrium"))
    lines += ["", "## Stage 2: the KKL observers", "",
              "ℓ_pde: residual of the PDE that makes T̂ map the plant onto the latent dynamics; "
              "ℓ_inv: mean |τ̂(T̂(x)) − x|²; ℓ_opt: mismatch between the observer's local gain "
              "and the optimal gain P̂⁻¹CᵀR⁻¹; ℓ_opt rel.: that mismatch relative to the optimal "
              "gain's size (computed for every variant, trained on only by kkl_opt and "
              "kkl_opt_latent); rate: certified contraction rate of the latent dynamics (1/s).",
              "",
              "| variant | ℓ_pde | ℓ_inv | ℓ_opt | ℓ_opt rel. | rate | train s |",
              "|---|---|---|---|---|---|---|"]
    regress = None
    for name, b in s2.get("variants", {}).items():
        if name == "kkl_regress":
            regress = b
            continue
        lines.append(f"| {name} | {_opt(b, 'l_pde')} | {_opt(b, 'l_inv')} | {_opt(b, 'l_opt')} "
                     f"| {_opt(b, 'l_opt_rel')} | {_opt(b, 'contraction_rate')} | "
                     f"{_opt(b, 'train_seconds', 3)} |")
    if regress is not None:
        lines += ["", *_regress_lines(regress)]
    for name, why in (s2.get("not_trained") or {}).items():
        lines += ["", f"{name}: {why}."]
    c = m["evaluation"].get("contraction") or {}
    if c:
        lines += ["", "Contraction of kkl_opt observed along the Test M trajectories (two latent "
                      "trajectories driven by the same y approach each other at this rate; the "
                      "certificate promises at least the certified rate): median observed "
                      f"{_opt(c, 'observed_rate_median')} vs certified "
                      f"{_opt(c, 'certified_rate')} 1/s; bound holds at every sample: "
                      f"{c.get('bound_holds')}."]
    return lines + [""]


def _regress_lines(b: Mapping) -> list[str]:
    """kkl_regress: its filter banks, which one the run kept and why."""
    cands = b.get("candidates") or []
    chosen = b.get("chosen")
    lines = ["kkl_regress: fixed filters ż = Fz + Gy, F = −diag(λ), no stage 1; T̂ and τ̂ "
             "regressed on noise-free simulated trajectories. The filter rates, chosen by the "
             f"run: output rate ω = {_opt(b, 'omega')} /s, one bank of rates per candidate, "
             f"each fitted and scored on {b.get('val_traj', '—')} validation trajectories of "
             "their own seed (Test M); the lowest RMSE is kept.", "",
             "| bank | λ from | λ to | validation RMSE, Test M | held-out τ̂ RMS | kept |",
             "|---|---|---|---|---|---|"]
    for i, c in enumerate(cands):
        lines.append(f"| {i + 1} | {_opt(c, 'lam_min')} | {_opt(c, 'lam_max')} | "
                     f"{_opt(c, 'val_rmse')} | {_opt(c, 'tau_rms_screen')} | "
                     f"{'yes' if i == chosen else ''} |")
    fit = b.get("fit") or {}
    lines += ["", f"Kept bank fitted in {_opt(b, 'train_seconds', 3)} s (every bank included); "
              f"held-out RMS error of τ̂ {_opt(fit, 'tau_rms')}."]
    return lines


def _files(m: Mapping, names: list[str]) -> list[str]:
    variants = list(m.get("stage2", {}).get("variants", {}))
    lines = ["## Files in this run directory", "",
             "- `run.json`: what was asked (system, preset, seed, Q, R); `kkl-casadi evaluate` "
             "reads it",
             "- `metrics.json`: every number of this report, and more (machine-readable)",
             "- `report.md`: this report",
             "- `stage1/info_inv.pt`, `stage1/stage1.json`: the stage-1 network P̂⁻¹ and its "
             "metrics"]
    for v in variants:
        lines.append(f"- `stage2/observer_{v}.pt`, `stage2/stage2_{v}.json`: the observer "
                     f"`{v}` and its training metrics")
    compared = sorted({_COMPARE.match(n).group(1) for n in names if _COMPARE.match(n)}
                      - {"pgain", "ekf"})
    if compared:
        lines.append("- `compare_R/`: stage 1 and " + ", ".join(f"`{c}`" for c in compared)
                     + " trained with the comparison weight R (same layout as `stage1/` and "
                     "`stage2/`)")
    shown = m.get("figure_trajectories") or {}
    for fig in m.get("figures", []):
        lines.append(f"- `{fig}`: {_figure_text(fig, shown)}")
    lines.append("- checkpoints are written atomically; rerunning the same `kkl-casadi run` "
                 "command resumes from them")
    return lines + [""]


def _warnings(m: Mapping) -> list[str]:
    """The system's weak-observability warnings (:meth:`SymbolicSystem.check_observability`)."""
    ob = m.get("observability") or {}
    if not ob.get("warnings"):
        return []
    return (["## Warnings", ""] + [f"- {w}" for w in ob["warnings"]]
            + [f"- (rank test of ∂O/∂x at {ob.get('n_points')} sampled states: full rank on "
               f"{100 * float(ob.get('full_rank_share', 0)):.1f} %, scaled σ_min/σ_max median "
               f"{_num(ob.get('sigma_ratio_median'))}, smallest "
               f"{_num(ob.get('sigma_ratio_min'))})", ""])


def write_report(metrics: Mapping) -> str:
    """Markdown report of one run, from the metrics dict of ``metrics.json``.

    Parameters
    ----------
    metrics : mapping
        The dict :func:`kkl_casadi.job.pipeline.run` returns (or ``metrics.json`` loaded back,
        where ``null`` stands for ``inf``): ``system``, ``preset``, ``seed``, ``Q``, ``R``,
        ``stage1``, ``stage2`` (with ``variants``), ``evaluation`` (with ``protocol`` and one
        block per test), ``figures``; optionally ``figure_trajectories`` (figure file name ->
        ``{"test", "index", "n_traj"}``, :attr:`kkl_casadi.evaluation.figures.Figures.
        trajectories`), which names the trajectory each one-trajectory figure draws.

    Returns
    -------
    str
        The report; a smoke-preset report opens with :data:`SMOKE_BANNER`.

    Raises
    ------
    DataError
        If ``metrics`` lacks the ``evaluation`` block or its ``protocol``.
    """
    if not isinstance(metrics, Mapping):
        raise DataError(f"write_report takes the metrics dict of a run, got "
                        f"{type(metrics).__name__}")
    ev = metrics.get("evaluation")
    if not isinstance(ev, Mapping) or not isinstance(ev.get("protocol"), Mapping):
        raise DataError("metrics has no evaluation.protocol block: pass the dict that "
                        "`kkl-casadi run` writes to metrics.json")
    names: list[str] = []
    for test in _test_names(ev):
        names += [n for n in ev[test] if n not in names]
    preset = metrics.get("preset")
    lines = [f"# kkl-casadi run: {metrics.get('system')} ({preset} preset, seed "
             f"{metrics.get('seed')})", ""]
    if preset == "smoke":
        lines += [SMOKE_BANNER, ""]
    spec = metrics.get("system_spec")
    lines += [(f"System `{spec}`; " if spec else "")
              + f"Q = {np.asarray(metrics.get('Q')).tolist()}, "
              f"R = {np.asarray(metrics.get('R')).tolist()}; kkl-casadi "
              f"{metrics.get('versions', {}).get('kkl_casadi', '?')}, evaluation protocol "
              f"version {metrics.get('protocol_version', 1)}.", ""]
    lines += _warnings(metrics)
    lines += _protocol(ev)
    lines += _results(ev)
    lines += _yardstick(ev)
    lines += _observers(names)
    lines += _stages(metrics)
    lines += _files(metrics, names)
    return "\n".join(lines)
