"""Seeds and RNG hygiene (kkl_casadi.seeding): training and loading leave torch's global RNG
alone, seeds of any size work, modules follow the default dtype, provenance is checked."""

import numpy as np
import pytest
import torch

from kkl_casadi import systems
from kkl_casadi.errors import CheckpointError, ConfigError
from kkl_casadi.kkl import LinearLatent, NodeREN, ScaledMLP, load_observer, train_observer
from kkl_casadi.riccati import ConstantInfoInv, load_info_inv, train_info_inv
from kkl_casadi.seeding import check_seed, generator

TINY1 = dict(n_train=256, n_val=64, epochs=1, batch=128, polish_iters=0, polish_n=128, sup_n=16,
             grid=5)
TINY2 = dict(n_train=64, n_val=32, iters=4, batch=16, val_every=4, ckpt_every=4)


def _global_state():
    return torch.random.get_rng_state().clone()


def test_generator_wraps_any_seed_and_keeps_small_seeds():
    big = 2 ** 70 + 12345
    g = generator(big, mult=1_000_033, offset=7)
    ref = torch.Generator().manual_seed((big * 1_000_033 + 7) % 2 ** 64)
    assert torch.equal(torch.rand(5, generator=g), torch.rand(5, generator=ref))
    # below 2⁶⁴ the stream is exactly torch's for the plain formula
    assert torch.equal(torch.rand(3, generator=generator(3, mult=100003, offset=2)),
                       torch.rand(3, generator=torch.Generator().manual_seed(3 * 100003 + 2)))
    for bad in (-1, 1.5, True, "3"):
        with pytest.raises(ConfigError):
            check_seed(bad)


def test_training_and_loading_leave_the_global_rng_alone(tmp_path):
    vdp = systems.van_der_pol()
    torch.manual_seed(1234)
    before = _global_state()
    info, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2 ** 50, out=tmp_path,
                         options=TINY1, progress=False)
    obs, _ = train_observer(vdp, info, np.eye(2), 1.0, variant="kkl_opt", preset="smoke",
                            seed=2 ** 60 + 1, out=tmp_path, options=TINY2, progress=False)
    load_info_inv(tmp_path)
    load_observer(tmp_path, vdp, variant="kkl_opt")
    assert torch.equal(_global_state(), before)
    # the same huge seeds give the same numbers again
    info2, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", seed=2 ** 50, options=TINY1,
                          progress=False)
    x = torch.rand(7, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(info(x), info2(x))


def test_modules_follow_the_default_dtype():
    old = torch.get_default_dtype()
    try:
        for dt in (torch.float64, torch.float32):
            torch.set_default_dtype(dt)
            assert NodeREN(3, 1, 4, rate=0.1).X.dtype == dt
            assert LinearLatent(2, 1).D.dtype == dt
            assert ScaledMLP(2, 3, 4, 1, in_center=None, in_scale=None).linears[0].weight.dtype \
                == dt
    finally:
        torch.set_default_dtype(old)


def test_train_observer_refuses_a_foreign_info_inv(tmp_path):
    vdp, duff = systems.van_der_pol(), systems.reverse_duffing()
    info, _ = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", out=tmp_path, options=TINY1,
                         progress=False)
    loaded = load_info_inv(tmp_path)
    with pytest.raises(CheckpointError, match="van_der_pol|vdp"):
        train_observer(duff, loaded, np.eye(2), 1.0, variant="kkl_opt", preset="smoke",
                       options=TINY2, progress=False)
    with pytest.raises(CheckpointError, match="R"):
        train_observer(vdp, loaded, np.eye(2), 0.01, variant="kkl_opt", preset="smoke",
                       options=TINY2, progress=False)
    with pytest.raises(CheckpointError, match="Q"):
        train_observer(vdp, loaded, 2 * np.eye(2), 1.0, variant="kkl_opt", preset="smoke",
                       options=TINY2, progress=False)
    # a module without recorded provenance (the exact linear P⁻¹) is the user's choice
    train_observer(vdp, ConstantInfoInv(np.eye(2)), np.eye(2), 1.0, variant="kkl_contract",
                   preset="smoke", options=TINY2, progress=False)


def test_finished_stage1_is_returned_without_new_work(tmp_path, monkeypatch):
    import kkl_casadi.riccati.problem as problem
    import kkl_casadi.riccati.train as tr
    vdp = systems.van_der_pol()
    info, m = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", out=tmp_path,
                             options=TINY1, progress=False)

    def no_work(*a, **k):
        raise AssertionError("a finished run integrated Riccati targets again")
    monkeypatch.setattr(problem, "riccati_targets", no_work)
    monkeypatch.setattr(tr, "stage1_metrics", no_work)
    info2, m2 = train_info_inv(vdp, np.eye(2), 1.0, preset="smoke", out=tmp_path,
                               options=TINY1, progress=False)
    x = torch.rand(9, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    assert torch.equal(info(x), info2(x))
    assert m2["pdre_residual_mse"] == m["pdre_residual_mse"]
    # other options are not "finished": the checkpoint refuses them instead
    with pytest.raises(CheckpointError):
        train_info_inv(vdp, np.eye(2), 0.5, preset="smoke", out=tmp_path, options=TINY1,
                   progress=False)
