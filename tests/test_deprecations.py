"""The spellings that version 0.2.0 renamed (CHANGELOG.md, "Deprecated"): each old one warns
once per process with a DeprecationWarning that names the new one, and does exactly what the
new one does (the same numbers, the same files). Old run directories still load, resume and
export."""

import argparse
import json
import os
import re
import subprocess
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch

import kkl_casadi
import kkl_casadi._deprecation as deprecation
from kkl_casadi import storage, systems
from kkl_casadi.job import cli
from kkl_casadi.job import export_run
from kkl_casadi.kkl import load_observer, train_observer
from kkl_casadi.kkl.checkpoint import CKPT_KIND, observer_path, stage2_json_path
from kkl_casadi.options import LEGACY_VARIANTS, VARIANTS, canonical_variant
from kkl_casadi.riccati import ConstantInfoInv, train_info_inv

ROOT = Path(__file__).resolve().parents[1]
#: a few Adam steps, no Levenberg–Marquardt: the plumbing, not the quality
TINY2 = {"iters": 3, "lm_steps": 0, "val_every": 3, "ckpt_every": 3}
#: one epoch, no polish
TINY1 = {"epochs": 1, "polish_iters": 0}


@pytest.fixture(autouse=True)
def fresh_registry(monkeypatch):
    """Every test starts as a fresh process would: nothing said yet."""
    monkeypatch.setattr(deprecation, "_said", set())


@pytest.fixture(scope="module")
def vdp():
    return systems.van_der_pol()


def _same_state(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _numbers(metrics: dict) -> dict:
    """The metrics without wall-clock timings."""
    return {k: v for k, v in metrics.items() if "seconds" not in k}


def _stage2(system, info, variant, seed=1, out=None, **kw):
    return train_observer(system, info, 1.0, 1.0, variant=variant, preset="smoke", seed=seed,
                          out=out, progress=False, **kw)


# 1. the variant spellings ---------------------------------------------------------------------

@pytest.mark.parametrize("old", sorted(LEGACY_VARIANTS))
def test_old_variant_spelling_warns_and_trains_the_same_observer(vdp, old):
    new = LEGACY_VARIANTS[old]
    info = ConstantInfoInv(np.eye(2))
    ref, m_ref = _stage2(vdp, info, new, options=TINY2)
    with pytest.warns(DeprecationWarning, match=rf"'{old}' is spelled '{new}'.*0\.3\.0"):
        obs, m = _stage2(vdp, info, old, options=TINY2)
    assert obs.name == new and m["variant"] == new
    assert _same_state(obs.model, ref.model)
    assert _numbers(m) == _numbers(m_ref)


def test_the_old_spellings_are_those_of_the_changelog():
    assert LEGACY_VARIANTS == {"opt": "kkl_opt", "opt_latent": "kkl_opt_latent",
                               "contract": "kkl_contract", "heuristic": "kkl_heuristic"}
    assert set(LEGACY_VARIANTS.values()) == set(VARIANTS)


@pytest.mark.parametrize("old", sorted(LEGACY_VARIANTS))
def test_canonical_variant_warns_once_per_process(old):
    with pytest.warns(DeprecationWarning, match=rf"'{old}' is spelled '{LEGACY_VARIANTS[old]}'"):
        assert canonical_variant(old) == LEGACY_VARIANTS[old]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert canonical_variant(old) == LEGACY_VARIANTS[old]   # said already: silent
        for new in VARIANTS:
            assert canonical_variant(new) == new                 # the new spelling: silent
    assert [w for w in seen if issubclass(w.category, DeprecationWarning)] == []


# 2. the option keywords and train_info --------------------------------------------------------

def test_train_observer_config_keyword_warns_and_equals_options(vdp):
    info = ConstantInfoInv(np.eye(2))
    opts = dict(TINY2, nz=4, rate=0.05)
    ref, m_ref = _stage2(vdp, info, "kkl_contract", options=opts)
    with pytest.warns(DeprecationWarning,
                      match=r"train_observer\(config=\.\.\.\) is spelled "
                            r"train_observer\(options=\.\.\.\)"):
        obs, m = _stage2(vdp, info, "kkl_contract", config=opts)
    assert obs.nz == 4 and m["iters"] == 3
    assert _same_state(obs.model, ref.model)
    assert _numbers(m) == _numbers(m_ref)


@pytest.fixture(scope="module")
def stage1_ref(vdp):
    """Stage 1 with the new spelling: train_info_inv(..., options=...)."""
    return train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2, progress=False,
                          options=TINY1)


@pytest.mark.parametrize("spelling", ["kkl_casadi.train_info", "kkl_casadi.riccati.train_info",
                                      "overrides="])
def test_old_stage1_spellings_warn_and_equal_train_info_inv(vdp, stage1_ref, spelling):
    ref, m_ref = stage1_ref
    kw = dict(preset="smoke", seed=2, progress=False)
    if spelling == "overrides=":
        match = r"train_info_inv\(overrides=\.\.\.\) is spelled train_info_inv\(options=\.\.\.\)"
        fn, kw["overrides"] = train_info_inv, TINY1
    else:
        match = r"train_info is spelled train_info_inv"
        fn, kw["options"] = (kkl_casadi.train_info if spelling.startswith("kkl_casadi.train")
                             else kkl_casadi.riccati.train_info), TINY1
    with pytest.warns(DeprecationWarning, match=match):
        net, m = fn(vdp, np.eye(2), 1.0, **kw)
    assert _same_state(net, ref)
    assert _numbers(m) == _numbers(m_ref)
    assert kkl_casadi.train_info is kkl_casadi.riccati.train_info


# 3. the moved modules, each in a fresh interpreter ---------------------------------------------

#: shim -> the module it moved to (CHANGELOG.md)
MOVED = {
    "kkl_casadi.deploy": "kkl_casadi.torch_to_casadi",
    "kkl_casadi.deploy.translate": "kkl_casadi.torch_to_casadi.functions",
    "kkl_casadi.deploy.export": "kkl_casadi.torch_to_casadi.files",
    "kkl_casadi.deploy.ekf": "kkl_casadi.torch_to_casadi.ekf",
    "kkl_casadi.deploy.errors": "kkl_casadi.torch_to_casadi.errors",
    "kkl_casadi.export": "kkl_casadi.casadi_to_torch",
    "kkl_casadi.export.translate": "kkl_casadi.casadi_to_torch.generate",
    "kkl_casadi.export.ops": "kkl_casadi.casadi_to_torch.ops",
}
#: a shim's names that must be the new modules' own objects: (old module, name, new module)
SAME_OBJECTS = [
    ("kkl_casadi.deploy", "to_casadi", "kkl_casadi.torch_to_casadi"),
    ("kkl_casadi.deploy", "export_run", "kkl_casadi.job"),
    ("kkl_casadi.deploy.translate", "to_casadi", "kkl_casadi.torch_to_casadi.functions"),
    ("kkl_casadi.deploy.translate", "observer_functions", "kkl_casadi.torch_to_casadi.functions"),
    ("kkl_casadi.deploy.translate", "info_inv_function", "kkl_casadi.torch_to_casadi.functions"),
    ("kkl_casadi.deploy.export", "export_run", "kkl_casadi.job"),
    ("kkl_casadi.deploy.export", "save_function", "kkl_casadi.torch_to_casadi.files"),
    ("kkl_casadi.deploy.export", "write_c_sources", "kkl_casadi.torch_to_casadi.files"),
    ("kkl_casadi.deploy.export", "build_c", "kkl_casadi.torch_to_casadi.files"),
    ("kkl_casadi.deploy.export", "find_c_compiler", "kkl_casadi.torch_to_casadi.files"),
    ("kkl_casadi.deploy.ekf", "ekf_step_function", "kkl_casadi.torch_to_casadi.ekf"),
    ("kkl_casadi.deploy.errors", "DeployError", "kkl_casadi.torch_to_casadi.errors"),
    ("kkl_casadi.deploy.errors", "CompilerNotFoundError", "kkl_casadi.torch_to_casadi.errors"),
    ("kkl_casadi.export", "to_torch", "kkl_casadi.casadi_to_torch"),
    ("kkl_casadi.export.translate", "to_torch", "kkl_casadi.casadi_to_torch.generate"),
    ("kkl_casadi.export.translate", "TorchFunction", "kkl_casadi.casadi_to_torch.generate"),
    ("kkl_casadi.export.ops", "OPS", "kkl_casadi.casadi_to_torch.ops"),
]
#: the interpreter of the "-W default" run: the new modules, then every shim and its names
_CHECK = """
import importlib, json, sys, warnings
moved, same = json.loads(sys.argv[1]), json.loads(sys.argv[2])
with warnings.catch_warnings(record=True) as seen:  # the new places first: no warning at all
    warnings.simplefilter("always")
    import kkl_casadi, kkl_casadi.torch_to_casadi, kkl_casadi.casadi_to_torch, kkl_casadi.job
    kkl_casadi.to_casadi, kkl_casadi.to_torch, kkl_casadi.export_run
clean = [str(w.message) for w in seen if "kkl-casadi" in str(w.message)]
mods = {m: importlib.import_module(m) for m in moved}
bad = [f"{o}.{n}" for o, n, new in same
       if getattr(mods[o], n) is not getattr(importlib.import_module(new), n)]
for old, new in moved.items():  # the star re-exports: every public name of the new module
    target = importlib.import_module(new)
    bad += [f"{old}.{n}" for n in getattr(target, "__all__", [])
            if getattr(mods[old], n, None) is not getattr(target, n)]
print(json.dumps({"new_modules_warned": clean, "not_the_same": bad}))
"""


def _python(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def _moved_text(old: str) -> str:
    new = MOVED[old]
    return f"DeprecationWarning: {old} moved to {new} in kkl-casadi 0.2.0; import {new}"


@pytest.fixture(scope="module")
def shim_runs():
    """``-W error::DeprecationWarning -c "import M"`` for the modules CHANGELOG.md names first,
    and one ``-W default`` interpreter that imports every shim (two at a time)."""
    named = ["kkl_casadi.deploy", "kkl_casadi.deploy.translate", "kkl_casadi.deploy.export",
             "kkl_casadi.export", "kkl_casadi.export.translate"]
    jobs = {m: ("-W", "error::DeprecationWarning", "-c", f"import {m}") for m in named}
    jobs["default"] = ("-W", "default", "-c", _CHECK, json.dumps(MOVED), json.dumps(SAME_OBJECTS))
    with ThreadPoolExecutor(max_workers=2) as pool:
        done = {k: pool.submit(_python, *a) for k, a in jobs.items()}
        return {k: f.result() for k, f in done.items()}


@pytest.mark.parametrize("module", ["kkl_casadi.deploy", "kkl_casadi.deploy.translate",
                                    "kkl_casadi.deploy.export", "kkl_casadi.export",
                                    "kkl_casadi.export.translate"])
def test_importing_a_moved_module_is_an_error_under_W_error(shim_runs, module):
    res = shim_runs[module]
    assert res.returncode != 0, res.stdout
    # the package is imported first, so its own warning is the one that stops the import
    top = ".".join(module.split(".")[:2])
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(_moved_text(top)), res.stderr[-2000:]
    assert "0.3.0" in last


def test_moved_modules_warn_once_each_and_reexport_the_new_objects(shim_runs):
    """-W default: the new modules import silently; then each shim warns once, naming its new
    place, and its names are the new modules' objects."""
    res = shim_runs["default"]
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.strip().splitlines()[-1]) == {"new_modules_warned": [],
                                                                "not_the_same": []}
    for old in MOVED:  # each shim names its own new place, once
        assert len(re.findall(re.escape(_moved_text(old)) + r" \(it stops working in "
                              r"kkl-casadi 0\.3\.0\)", res.stderr)) == 1, (old, res.stderr)


# 4. the command line ---------------------------------------------------------------------------

def test_cli_variant_type_maps_old_spellings_with_one_warning_line(capsys):
    for old, new in LEGACY_VARIANTS.items():
        assert cli._variant_arg(old) == new
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--variant {old} is spelled {new}" in err[0], err
        assert "0.3.0" in err[0]
    for new in VARIANTS:
        assert cli._variant_arg(new) == new
        assert capsys.readouterr().err == ""
    for bad in ("nope", "kkl_regress_typo", "OPT"):
        with pytest.raises(argparse.ArgumentTypeError, match="unknown variant"):
            cli._variant_arg(bad)
    args = cli.build_parser().parse_args(["export", "DIR", "--variant", "opt_latent"])
    assert args.variant == "kkl_opt_latent"
    args = cli.build_parser().parse_args(["train-observer", "vdp", "--info", "I", "--variant",
                                          "heuristic"])
    assert args.variant == "kkl_heuristic"
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["export", "DIR", "--variant", "nope"])
    assert "unknown variant 'nope'" in capsys.readouterr().err


def test_cli_train_observer_with_old_variant_trains_the_same_observer(vdp, tmp_path, capsys):
    info = tmp_path / "info"
    assert cli.main(["train-info", "vdp", "--preset", "smoke", "--seed", "1", "--out",
                     str(info), "--quiet"]) == 0
    capsys.readouterr()
    runs = {}
    for spelling in ("opt", "kkl_opt"):
        out = tmp_path / spelling
        assert cli.main(["train-observer", "vdp", "--preset", "smoke", "--seed", "1",
                         "--info", str(info), "--variant", spelling, "--out", str(out),
                         "--quiet", "--json"]) == 0
        cap = capsys.readouterr()
        runs[spelling] = (out, json.loads(cap.out), cap.err)
    (old_out, old_m, old_err), (new_out, new_m, new_err) = runs["opt"], runs["kkl_opt"]
    assert "--variant opt is spelled kkl_opt" in old_err
    assert "spelled" not in new_err
    assert old_m["variant"] == "kkl_opt" and _numbers(old_m) == _numbers(new_m)
    # files under the new name only
    assert sorted(p.name for p in old_out.iterdir()) == sorted(p.name for p in new_out.iterdir())
    assert (old_out / "observer_kkl_opt.pt").is_file()
    assert not (old_out / "observer_opt.pt").exists()
    a = load_observer(old_out, vdp, variant="kkl_opt")
    b = load_observer(new_out, vdp, variant="kkl_opt")
    assert _same_state(a.model, b.model)


# 5. run directories written by 0.1 --------------------------------------------------------------

def _to_01_names(stage2: Path, variant: str) -> None:
    """Make ``stage2/`` look as 0.1 wrote it: the old file names, the old spelling recorded."""
    old = LEGACY_VARIANTS_INV[variant]
    ckpt, js = stage2 / f"observer_{variant}.pt", stage2 / f"stage2_{variant}.json"
    meta, state = storage.load_checkpoint(ckpt, CKPT_KIND)
    meta.update(variant=old, name=old)
    storage.save_checkpoint(stage2 / f"observer_{old}.pt", CKPT_KIND, meta, state)
    ckpt.unlink()
    m = json.loads(js.read_text())
    m.update(variant=old, name=old)
    (stage2 / f"stage2_{old}.json").write_text(json.dumps(m))
    js.unlink()


LEGACY_VARIANTS_INV = {v: k for k, v in LEGACY_VARIANTS.items()}


def test_old_stage2_directory_loads_and_resumes(vdp, tmp_path):
    info = ConstantInfoInv(np.eye(2))
    d = tmp_path / "stage2"
    ref, m_ref = _stage2(vdp, info, "kkl_contract", out=d, options=TINY2)
    _to_01_names(d, "kkl_contract")
    assert sorted(p.name for p in d.iterdir()) == ["observer_contract.pt", "stage2_contract.json"]
    assert observer_path(d, "kkl_contract") == d / "observer_contract.pt"
    assert stage2_json_path(d, "kkl_contract") == d / "stage2_contract.json"
    # a directory with neither file gets the new name
    assert observer_path(tmp_path, "kkl_contract") == tmp_path / "observer_kkl_contract.pt"

    obs = load_observer(d, vdp, variant="kkl_contract")
    assert obs.meta["variant"] == "contract" and obs.name == "kkl_contract"
    assert _same_state(obs.model, ref.model)
    with pytest.warns(DeprecationWarning, match="'contract' is spelled 'kkl_contract'"):
        assert _same_state(load_observer(d, vdp, variant="contract").model, ref.model)
    assert _same_state(load_observer(d / "observer_contract.pt", vdp).model, ref.model)

    # resume: the finished checkpoint is returned, not trained again, and stays where it is
    _, st = storage.load_checkpoint(d / "observer_contract.pt", CKPT_KIND)
    again, m = _stage2(vdp, info, "kkl_contract", out=d, options=TINY2)
    assert m["train_seconds"] == float(st["train_seconds"])
    assert _same_state(again.model, ref.model)
    assert _numbers(m) == _numbers(m_ref)
    assert sorted(p.name for p in d.iterdir()) == ["observer_contract.pt", "stage2_contract.json"]
    # a variant the directory does not hold is still refused
    with pytest.raises(kkl_casadi.KKLError):
        load_observer(d, vdp, variant="kkl_opt")


@pytest.fixture(scope="module")
def small_run(vdp, tmp_path_factory):
    """A run directory as ``kkl-casadi export`` reads it (run.json, stage1/, stage2/), made
    from tiny trainings instead of a whole ``kkl_casadi.run``."""
    d = tmp_path_factory.mktemp("run") / "run"
    info, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=3, out=d / "stage1",
                             progress=False, options=TINY1)
    _stage2(vdp, info, "kkl_opt_latent", seed=3, out=d / "stage2", options=TINY2)
    storage.atomic_write_json(d / "run.json", {
        "system": "vdp", "system_name": vdp.name, "fingerprint": vdp.fingerprint,
        "preset": "smoke", "seed": 3, "Q": np.eye(2).tolist(), "R": [[1.0]],
        "compare_R": False})
    return d


def _exported(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_old_run_directory_exports_the_same_files(small_run, tmp_path):
    new = export_run(small_run, variant="kkl_opt_latent", out=tmp_path / "new")
    assert "info_inv.casadi" in new["files"]
    _to_01_names(small_run / "stage2", "kkl_opt_latent")
    assert (small_run / "stage2" / "observer_opt_latent.pt").is_file()
    old = export_run(small_run, variant="kkl_opt_latent", out=tmp_path / "old")
    assert old["files"] == new["files"]
    a, b = _exported(tmp_path / "new"), _exported(tmp_path / "old")
    assert a.keys() == b.keys()
    for name in a:
        if name != "observer.json":
            assert a[name] == b[name], name
    ja, jb = (json.loads(x["observer.json"]) for x in (a, b))
    assert jb == ja and jb["variant"] == "kkl_opt_latent"
    # the old spelling of the variant, on the old directory
    with pytest.warns(DeprecationWarning, match="'opt_latent' is spelled 'kkl_opt_latent'"):
        export_run(small_run, variant="opt_latent", out=tmp_path / "old2")
    assert _exported(tmp_path / "old2") == b
    assert not (small_run / "stage2" / "observer_kkl_opt_latent.pt").exists()
