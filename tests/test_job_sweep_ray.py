"""The sweep's Ray backend (issue 40): ``kkl-casadi run vdp --seeds 0 1 --backend ray`` on a
local Ray instance writes the summary and the per-seed metrics of the process backend.

Both sweeps run the smoke preset of VdP over seeds 0 and 1, two at a time, through the command
line; their ``summary.json`` and each seed's ``metrics.json`` must have the same keys, the same
strings, booleans and nulls, and every number equal to 1e-12 relative — except the wall-clock
timings of :data:`TIMINGS`, which differ from one execution to the next.  Ray is the optional
``ray`` extra (CI installs it): without it, the module is skipped.
"""

import json
import math

import pytest

ray = pytest.importorskip("ray")

from kkl_casadi.errors import SystemDefinitionError  # noqa: E402  (after the skip)
from kkl_casadi.job import cli, sweep as sweep_mod  # noqa: E402

#: keys whose values are wall-clock times of this execution (seconds spent), left out of the
#: comparison — only checked to be present on both sides and non-negative numbers:
#: ``train_seconds`` (stage 1, stage 2 and each stage-2 variant's training), ``sim_seconds``
#: (each observer's simulation of a test set), ``total_seconds`` (the whole run) and
#: ``wall_seconds`` (``{"training", "evaluation"}``).  Summaries hold none.  The keys named
#: ``conv_time_*`` are *simulated* convergence times of the observers (plant time, a result):
#: they are compared like every other number.
TIMINGS = frozenset({"train_seconds", "sim_seconds", "total_seconds", "wall_seconds"})
REL = 1e-12


@pytest.fixture(scope="module")
def local_ray():
    """A fresh local Ray instance of 2 CPUs (never a cluster named by the environment), shared
    by this module's tests and shut down after them."""
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("RAY_ADDRESS", raising=False)
        if ray.is_initialized():
            ray.shutdown()
        ray.init(num_cpus=2, include_dashboard=False)
        try:
            yield ray
        finally:
            ray.shutdown()


def _timing(v) -> bool:
    if isinstance(v, dict):
        return all(_timing(x) for x in v.values())
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0


def _compare(a, b, where: str, seen: dict) -> None:
    """``a`` and ``b`` (loaded JSON) agree: same keys, same non-numbers, numbers to REL."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), \
            f"{where}: keys {sorted(a)} vs {sorted(b) if isinstance(b, dict) else b!r}"
        for k in a:
            if k in TIMINGS:
                assert _timing(a[k]) and _timing(b[k]), f"{where}/{k}: {a[k]!r}, {b[k]!r}"
                seen["timings"] += 1
            else:
                _compare(a[k], b[k], f"{where}/{k}", seen)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), f"{where}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            _compare(x, y, f"{where}[{i}]", seen)
    elif isinstance(a, (int, float)) and not isinstance(a, bool):
        assert type(a) is type(b), f"{where}: {a!r} vs {b!r}"
        seen["numbers"] += 1
        if math.isnan(a) or math.isinf(a):
            assert (math.isnan(a) and math.isnan(b)) or a == b, f"{where}: {a!r} vs {b!r}"
            return
        rel = abs(a - b) / max(abs(a), abs(b)) if a != b else 0.0
        seen["max_rel"] = max(seen["max_rel"], rel)
        assert rel <= REL, f"{where}: {a!r} vs {b!r} (relative {rel:.3g})"
    else:  # str, bool, None
        assert type(a) is type(b) and a == b, f"{where}: {a!r} vs {b!r}"
        seen["others"] += 1


def _sweep(out, backend: str) -> None:
    rc = cli.main(["run", "vdp", "--seeds", "0", "1", "--jobs", "2", "--backend", backend,
                   "--preset", "smoke", "--no-compare-R", "--out", str(out), "--quiet"])
    assert rc == 0, backend


def test_ray_sweep_equals_the_process_sweep(tmp_path, local_ray, monkeypatch, capsys):
    calls = []
    real = sweep_mod._sweep_ray

    def spy(*args, **kwargs):  # the seeds really ran as Ray tasks
        calls.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(sweep_mod, "_sweep_ray", spy)
    outs = {b: tmp_path / b for b in ("process", "ray")}
    _sweep(outs["process"], "process")
    assert not calls
    _sweep(outs["ray"], "ray")
    assert calls == [[0, 1]]
    capsys.readouterr()

    def load(backend, name):
        return json.loads((outs[backend] / name).read_text())

    seen = {"numbers": 0, "others": 0, "timings": 0, "max_rel": 0.0}
    proc, rays = load("process", "summary.json"), load("ray", "summary.json")
    assert proc["seeds"] == rays["seeds"] == [0, 1]
    # each seed's folder, OUT/seed_<s>: the same relative to its sweep's OUT
    for b, s in (("process", proc), ("ray", rays)):
        for row in s["per_seed"]:
            assert row.pop("dir") == str(outs[b] / f"seed_{row['seed']}")
    _compare(proc, rays, "summary.json", seen)
    assert seen["timings"] == 0  # a summary holds no timing
    n_summary = seen["numbers"]
    for seed in (0, 1):
        name = f"seed_{seed}/metrics.json"
        _compare(load("process", name), load("ray", name), name, seen)
    assert n_summary > 50 and seen["numbers"] > 3 * n_summary and seen["timings"] > 0
    with capsys.disabled():
        print(f"\nray vs process: {seen['numbers']} numbers ({n_summary} in summary.json), "
              f"largest relative difference {seen['max_rel']:.3g}; {seen['others']} strings, "
              f"booleans and nulls equal; {seen['timings']} timings left out")


def test_a_failed_ray_seed_raises_its_own_error(tmp_path, local_ray):
    # the process backend's error, not Ray's wrapper: the command line prints it as one line
    with pytest.raises(SystemDefinitionError) as info:
        sweep_mod.sweep("no_such_module_xyz:f", [0, 1], jobs=2, backend="ray",
                        out=tmp_path / "s", preset="smoke", compare_R=False, progress=False)
    assert type(info.value) is SystemDefinitionError
    assert "cannot import module 'no_such_module_xyz'" in str(info.value)
    assert "\n" not in str(info.value)
    assert isinstance(info.value.__cause__, ray.exceptions.RayTaskError)
