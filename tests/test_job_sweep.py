"""The multi-seed sweep (kkl_casadi.job.sweep): summary statistics and a local smoke sweep."""

import json

import numpy as np
import pytest

from kkl_casadi.errors import ConfigError
from kkl_casadi.job.sweep import report, summarize, sweep


def _metrics(seed, rm, rw, div=0):
    names = ["kkl_opt", "kkl_opt_latent", "kkl_contract", "kkl_heuristic", "pgain", "ekf",
             "open_loop"]

    def block(r):
        return {n: {"rmse": r[i], "diverged": div if n == "kkl_opt" else 0}
                for i, n in enumerate(names)}
    return {"system": "vdp", "preset": "quick", "seed": seed,
            "evaluation": {"protocol": {"n_traj": 100}, "M": block(rm), "W": block(rw)}}


def test_summary_statistics_by_hand():
    # Test-M ratios best/EKF: seed 0: 0.11/0.1 (kkl_opt_latent), seed 1: 0.12/0.1, seed 2:
    # 0.10/0.08 (kkl_contract is best there)
    res = {0: _metrics(0, [0.2, 0.11, 0.3, 0.5, 0.2, 0.1, 2.0], [0.4, 0.3, 0.5, 0.6, .3, .2, 2]),
           1: _metrics(1, [0.3, 0.12, 0.2, 0.5, 0.2, 0.1, 2.0], [0.4, 0.3, 0.5, 0.6, .3, .3, 2],
                       div=2),
           2: _metrics(2, [0.3, 0.12, 0.10, 0.5, 0.2, 0.08, 2.0], [.4, .3, .5, .6, .3, .2, 2])}
    s = summarize(res)
    ratios = [0.11 / 0.1, 0.12 / 0.1, 0.10 / 0.08]
    o = s["over_seeds"]["M_best_over_ekf"]
    assert o["median"] == pytest.approx(np.median(ratios), rel=1e-14)
    assert o["worst"] == pytest.approx(max(ratios), rel=1e-14)
    assert o["best"] == pytest.approx(min(ratios), rel=1e-14)
    assert o["spread"] == pytest.approx(max(ratios) - min(ratios), rel=1e-12)
    assert [r["M"]["best_kkl"] for r in s["per_seed"]] == ["kkl_opt_latent"] * 2 + \
        ["kkl_contract"]
    assert s["over_seeds"]["opt_latent_below_contract"] == 2
    assert s["over_seeds"]["learned_diverged"] == 4  # seed 1: 2 in M + 2 in W
    text = report(s)
    assert "| 2 | kkl_contract | ekf / ekf | 1.250 |" in text and "Smoke" not in text
    with pytest.raises(ConfigError):
        summarize({})


@pytest.mark.parametrize("kw", [dict(seeds=[]), dict(seeds=[1, 1]), dict(seeds=[-1]),
                                dict(seeds=[0], jobs=0), dict(seeds=[0], backend="slurm")])
def test_bad_sweeps_refused(kw, tmp_path):
    with pytest.raises(ConfigError):
        sweep("vdp", out=tmp_path / "s", preset="smoke", **kw)
    assert not (tmp_path / "s").exists()


def test_smoke_sweep_two_seeds_in_parallel(tmp_path):
    out = tmp_path / "sweep"
    s = sweep("vdp", [0, 1], jobs=2, out=out, preset="smoke", compare_R=False, progress=False)
    assert (out / "summary.json").is_file() and (out / "report.md").is_file()
    assert (out / "sweep_ratios.png").is_file()
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["seeds"] == [0, 1]
    # the summary is computed from each seed's own metrics.json
    for row in on_disk["per_seed"]:
        m = json.loads((out / f"seed_{row['seed']}" / "metrics.json").read_text())
        assert m["seed"] == row["seed"]
        ev = m["evaluation"]
        M = ev["M"]
        # the observer chosen on the validation trajectories, over the lowest RMSE of the
        # three filters (the yardstick), whichever each of them is
        sel = ev["selection"]
        chosen = min(sel["rmse"], key=sel["rmse"].get)
        assert row["M"]["best_kkl"] == chosen == sel["chosen"]
        ys = min(M[k]["rmse"] for k in ("ekf", "ukf", "ekf_ct"))
        assert row["M"]["yardstick"] == ev["yardstick"]["M"]["observer"]
        assert M[row["M"]["yardstick"]]["rmse"] == ys
        assert row["M"]["best_over_ekf"] == pytest.approx(M[chosen]["rmse"] / ys, rel=1e-14)
        assert m["protocol_version"] == on_disk["protocol_version"] == 2
    a, b = (json.loads((out / f"seed_{k}" / "metrics.json").read_text()) for k in (0, 1))
    assert a["evaluation"]["M"]["kkl_opt"]["rmse"] != b["evaluation"]["M"]["kkl_opt"]["rmse"]
    assert s["over_seeds"]["M_best_over_ekf"]["n"] == 2
    assert (out / "report.md").read_text().startswith("> **Smoke preset")


def test_summary_noise_free_test_and_weight_claim_by_hand():
    # Test N ratios best/EKF: 0.02/0.01, 0.03/0.02; §6.3: W RMSE of kkl_opt_latent trained with
    # R = 0.01 over R = 1: 0.2/0.3 (holds) and 0.5/0.3 (fails)
    res = {}
    for seed, (n_lat, n_ekf, w_low) in enumerate([(0.02, 0.01, 0.2), (0.03, 0.02, 0.5)]):
        m = _metrics(seed, [0.2, 0.11, 0.3, 0.5, 0.2, 0.1, 2.0], [0.4, 0.3, 0.5, 0.6, .3, .2, 2])
        m["R"] = [[1.0]]
        m["evaluation"]["N"] = {"kkl_opt_latent": {"rmse": n_lat}, "ekf": {"rmse": n_ekf},
                                "kkl_contract": {"rmse": 1.0}}
        m["evaluation"]["W"]["kkl_opt_latent_R0.01"] = {"rmse": w_low, "diverged": 0}
        res[seed] = m
    s = summarize(res)
    o = s["over_seeds"]
    assert o["N_best_over_ekf"]["median"] == pytest.approx(np.median([2.0, 1.5]), rel=1e-14)
    assert o["N_best_over_ekf"]["worst"] == pytest.approx(2.0, rel=1e-14)
    claims = [r["weight_claim"] for r in s["per_seed"]]
    assert claims[0]["W_low_over_high"] == pytest.approx(0.2 / 0.3, rel=1e-14)
    assert claims[1]["W_low_over_high"] == pytest.approx(0.5 / 0.3, rel=1e-14)
    assert [c["holds"] for c in claims] == [True, False] and o["weight_claim_holds"] == 1
    # the comparison observer is not a candidate for the best learned KKL
    assert all(r["W"]["best_kkl"] == "kkl_opt_latent" for r in s["per_seed"])
    assert "held for 1 of 2 seeds" in report(s)
    # the report gives Test N as the best observer's own RMSE beside the yardstick's
    assert "| 0.0200 (yardstick 0.0100) |" in report(s)


def test_summary_when_the_ekf_diverged_by_hand():
    # issue 39: seed 0's EKF diverged on 3 of 100 Test-M trajectories (its RMSE over all of them
    # is inf; over the other 97 it is 0.09), and on 2 of 100 Test-N ones (RMSE null, as
    # metrics.json stores inf); seeds 1 and 2 are normal.  A ratio to an infinite RMSE is not
    # 0.0: it is None with the reason, the ratio over the EKF's non-diverged trajectories beside
    # it, and the statistics over seeds leave that seed out and say so.
    rw = [0.4, 0.3, 0.5, 0.6, .3, .2, 2]
    res = {0: _metrics(0, [0.2, 0.11, 0.3, 0.5, 0.2, np.inf, 2.0], rw),
           1: _metrics(1, [0.3, 0.12, 0.2, 0.5, 0.2, 0.1, 2.0], rw),
           2: _metrics(2, [0.3, 0.12, 0.10, 0.5, 0.2, 0.08, 2.0], rw)}
    res[0]["evaluation"]["M"]["ekf"].update(diverged=3, rmse_finite=0.09, n_traj=100)
    for seed, m in res.items():
        m["evaluation"]["N"] = {"kkl_opt_latent": {"rmse": 0.02, "diverged": 0},
                                "kkl_contract": {"rmse": 0.03, "diverged": 0},
                                "ekf": {"rmse": 0.01, "diverged": 0}}
    res[0]["evaluation"]["N"]["ekf"] = {"rmse": None, "diverged": 2, "rmse_finite": 0.04,
                                        "n_traj": 100}
    s = summarize(res)
    r0 = s["per_seed"][0]
    M = r0["M"]
    assert M["best_kkl"] == "kkl_opt_latent" and M["rmse"]["ekf"] == np.inf
    assert M["best_over_ekf"] is None and M["opt_latent_over_ekf"] is None
    assert "diverged on 3 of 100" in M["best_over_ekf_reason"]
    assert "diverged on 3 of 100" in M["opt_latent_over_ekf_reason"]
    assert M["best_over_ekf_finite"] == pytest.approx(0.11 / 0.09, rel=1e-14)
    assert M["diverged"]["ekf"] == 3
    N = r0["N"]
    assert N["best_over_ekf"] is None and N["m_best_over_ekf"] is None
    assert "diverged on 2 of 100" in N["m_best_over_ekf_reason"]
    assert N["m_best_over_ekf_finite"] == pytest.approx(0.02 / 0.04, rel=1e-14)
    # Test W of seed 0 and every test of the other seeds are as before, with no reason
    assert r0["W"]["best_over_ekf"] == pytest.approx(0.3 / 0.2, rel=1e-14)
    assert r0["W"]["best_over_ekf_reason"] is None
    r1 = s["per_seed"][1]["M"]
    assert r1["best_over_ekf"] == pytest.approx(0.12 / 0.1, rel=1e-14)
    assert r1["best_over_ekf_reason"] is None
    assert r1["best_over_ekf_finite"] == pytest.approx(0.12 / 0.1, rel=1e-14)
    # over seeds: seed 0 is left out of Test M's and Test N's statistics, said so
    o = s["over_seeds"]
    ratios = [0.12 / 0.1, 0.10 / 0.08]
    for key in ("M_best_over_ekf", "M_opt_latent_over_ekf", "N_m_best_over_ekf"):
        assert o[key]["n"] == 2 and o[key]["left_out"] == 1, key
        [left] = o[key]["left_out_seeds"]
        assert left["seed"] == 0 and "diverged" in left["reason"]
    assert o["M_best_over_ekf"]["median"] == pytest.approx(np.median(ratios), rel=1e-14)
    assert o["M_best_over_ekf"]["best"] == pytest.approx(min(ratios), rel=1e-14)
    assert o["M_best_over_ekf"]["worst"] == pytest.approx(max(ratios), rel=1e-14)
    assert o["M_best_over_ekf"]["spread"] == pytest.approx(max(ratios) - min(ratios),
                                                           rel=1e-12)
    assert o["W_best_over_ekf"]["n"] == 3 and o["W_best_over_ekf"]["left_out"] == 0
    # the ratio over the EKF's non-diverged trajectories, over all seeds, beside it
    assert o["M_best_over_ekf_finite"]["n"] == 3
    assert o["M_best_over_ekf_finite"]["median"] == pytest.approx(0.11 / 0.09, rel=1e-14)
    assert o["M_best_over_ekf_finite"]["worst"] == pytest.approx(max(ratios), rel=1e-14)
    # the report prints no 0.000 for seed 0: the ratio over the 97 others, marked f3
    text = report(s)
    line = next(ln for ln in text.splitlines() if ln.startswith("| 0 |"))
    assert "0.000" not in line and f"{0.11 / 0.09:.3f}f3" in line
    assert "left out" in text and "diverged on 3 of 100" in text
    # the same from metrics.json as read back from disk (inf written as null)
    back = summarize(json.loads(json.dumps(res, default=float).replace("Infinity", "null")))
    assert back["per_seed"][0]["M"]["best_over_ekf"] is None
    assert "diverged on 3 of 100" in back["per_seed"][0]["M"]["best_over_ekf_reason"]
    assert back["over_seeds"]["M_best_over_ekf"]["left_out"] == 1
