"""SYSTEM.json parsing: description and expectation keys, typed errors for bad files."""

import json

import numpy as np
import pytest

import linear_check as lc

PLANT = {"A": [[0.0, 1.0], [-1.0, 1.0]], "C": [[1.0, 0.0]], "Q": [[1.0, 0.0], [0.0, 1.0]],
         "R": [[1.0]]}
HEURISTIC = {"F": [[-2.0, 0.0], [0.0, -3.0]], "G": [[1.0], [1.0]]}


def write(tmp_path, **data):
    path = tmp_path / "system.json"
    path.write_text(json.dumps(data))
    return path


def test_check_names_are_the_checks():
    res = lc.check(PLANT["A"], PLANT["C"], PLANT["Q"], PLANT["R"])
    assert tuple(res.checks) == lc.CHECK_NAMES


def test_optional_description_and_defaults(tmp_path):
    sf = lc.read_system(write(tmp_path, **PLANT))
    assert sf.name is None and sf.description is None
    assert sf.expect == "pass" and not sf.declares_expect
    assert sf.expect_reason is None and sf.expect_failed is None
    assert set(sf.kwargs) == {"A", "C", "Q", "R"}
    assert lc.load_system(write(tmp_path, **PLANT)) == sf.kwargs
    assert sf.header() == f"file:        {tmp_path / 'system.json'}"
    sf = lc.read_system(write(tmp_path, **PLANT, name="vdp", description=" at 0 ", seed=3.0,
                              nz=4))
    assert sf.name == "vdp" and sf.description == "at 0"
    assert sf.kwargs["seed"] == 3 and isinstance(sf.kwargs["seed"], int) and sf.kwargs["nz"] == 4
    assert sf.header().splitlines()[1:] == ["name:        vdp", "description: at 0"]


@pytest.mark.parametrize("extra, match", [
    ({"expect": "maybe"}, '"expect" must be "pass" or "fail"'),
    ({"expect": "fail"}, 'needs "expect_reason"'),
    ({"expect": "fail", "expect_reason": " "}, "non-empty string"),
    ({"expect_reason": "why"}, 'only go with "expect": "fail"'),
    ({"expect": "pass", "expect_failed": ["psi_equals_K_opt"]}, "only go with"),
    ({"expect": "fail", "expect_reason": "r", "expect_failed": "psi_equals_K_opt"},
     "non-empty list of check names"),
    ({"expect": "fail", "expect_reason": "r", "expect_failed": []}, "non-empty list"),
    ({"expect": "fail", "expect_reason": "r", "expect_failed": ["psi_equal_K"]},
     r"unknown check\(s\) \['psi_equal_K'\]"),
    ({"expect": "fail", "expect_reason": "r",
      "expect_failed": ["F_hurwitz", "F_hurwitz"]}, "lists a check twice"),
    ({"description": 3}, '"description" must be a non-empty string'),
    ({"name": ""}, '"name" must be a non-empty string'),
    ({"seed": 1.5}, '"seed" must be an integer'),
    ({"nz": True}, '"nz" must be an integer'),
    ({"nz": "4"}, '"nz" must be an integer'),
    ({"expected": "fail"}, r"unknown key\(s\) \['expected'\]"),
])
def test_bad_files(tmp_path, extra, match):
    with pytest.raises(lc.SystemFileError, match=match) as exc:
        lc.read_system(write(tmp_path, **PLANT, **extra))
    assert "\n" not in str(exc.value)


def test_bad_file_content(tmp_path):
    path = tmp_path / "x.json"
    path.write_text("[1, 2]")
    with pytest.raises(lc.SystemFileError, match="must hold a JSON object"):
        lc.read_system(path)
    path.write_bytes(b"\xff\xfe{")
    with pytest.raises(lc.SystemFileError, match="not readable JSON"):
        lc.read_system(path)
    with pytest.raises(lc.SystemFileError, match="give T or F, not both"):
        lc.read_system(write(tmp_path, **PLANT, T=[[1.0, 0.0], [0.0, 1.0]], F=[[-1.0]]))


def test_judge(tmp_path):
    failing = ["psi_equals_K_opt", "F_T_equals_T_A_KC", "spectrum_F_contains_A_KC",
               "covariance_equals_S"]
    res = lc.check(**lc.load_system(write(tmp_path, **PLANT, **HEURISTIC)))
    assert sorted(res.failed) == sorted(failing)
    good = lc.check(**lc.load_system(write(tmp_path, **PLANT)))
    assert good.passed

    def judge(result, **meta):
        return lc.read_system(write(tmp_path, **PLANT, **meta)).judge(result)

    o = judge(good)
    assert (o.as_expected, o.verdict) == (True, "passed")
    o = judge(res)
    assert (o.as_expected, o.verdict) == (False, "failed")
    assert o.message == "FAILED: " + ", ".join(res.failed)
    o = judge(res, expect="fail", expect_reason="heuristic")
    assert (o.as_expected, o.verdict) == (True, "failed as expected")
    o = judge(res, expect="fail", expect_reason="heuristic", expect_failed=failing[::-1])
    assert (o.as_expected, o.verdict) == (True, "failed as expected")
    o = judge(res, expect="fail", expect_reason="heuristic", expect_failed=failing[:2])
    assert (o.as_expected, o.verdict) == (False, "failed differently than expected")
    o = judge(good, expect="fail", expect_reason="heuristic")
    assert (o.as_expected, o.verdict) == (False, "passed unexpectedly")
    assert "heuristic" in o.message
    # annotate adds the expect keys only for files that declare "expect"
    sf = lc.read_system(write(tmp_path, **PLANT))
    d = sf.annotate(good.to_dict(), sf.judge(good))
    assert not {"expect", "as_expected"} & set(d)
    sf = lc.read_system(write(tmp_path, **PLANT, expect="pass"))
    d = sf.annotate(good.to_dict(), sf.judge(good))
    assert d["expect"] == "pass" and d["as_expected"] is True and "expect_reason" not in d
    np.testing.assert_array_equal(d["S"], good.S)
