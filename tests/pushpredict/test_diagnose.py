"""pushpredict diagnose, and train's report of the bandwidths it chose."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pushpredict_core"))
from sliding_block import sliding_episodes

from pushpredict.cli import main
from pushpredict_core.predictors.kdef import DEFAULT_FINGER_SLACK
from pushpredict_data.bags import write_episodes


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("diag")
    write_episodes(d / "train.mcap", sliding_episodes(16, 51, 20))
    write_episodes(d / "test.mcap", sliding_episodes(4, 52, 20))
    return d


def test_train_prints_the_chosen_bandwidths_and_diagnose_reports(tmp_path, bags, capsys) -> None:
    model = tmp_path / "m.npz"
    assert main(["train", "--predictor", "KDEF-GA", "--param", "quat", "--selection-budget", "15",
                 "--data", str(bags / "train.mcap"), "--out", str(model)]) == 0
    out = capsys.readouterr().out
    assert "bandwidths (learned" in out and "held-out pushes" in out and "agent_rel.p x" in out
    assert main(["diagnose", "--model", str(model), "--data", str(bags / "test.mcap"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    s = doc["one_step"]["box"]
    assert s["steps"] == 80 and 0 < s["moving_steps"] <= 80
    assert set(s["effective_neighbours"]) == {"global", "agent"}
    assert all(1.0 <= v <= 100.0 for v in s["effective_neighbours"].values())
    assert doc["rollout"]["all"]["episodes"] == 4
    assert doc["static"]["all"]["E_av_norm"] <= 1.0 + 1e-9
    # contact constraint on by default: the finger never deeper than the slack (3 mm)
    assert doc["penetration_m"]["max"] <= DEFAULT_FINGER_SLACK + 1e-9
    assert doc["bandwidths"]["mode"] == "learned" and doc["bandwidths"]["selection"]["holdout_pushes"] == 2
    # the static predictor: no motion at all, so the motion ratio is 0 and every moving step has a zero mode
    static = tmp_path / "s.npz"
    assert main(["train", "--predictor", "static", "--data", str(bags / "train.mcap"), "--out", str(static)]) == 0
    capsys.readouterr()
    assert main(["diagnose", "--model", str(static), "--data", str(bags / "test.mcap"), "--json"]) == 0
    sd = json.loads(capsys.readouterr().out)["one_step"]["box"]
    assert sd["motion_ratio_median"] == 0.0 and sd["zero_mode_share"] == 1.0 and sd["error_ratio"] == pytest.approx(1.0)
    assert main(["diagnose", "--model", str(static), "--data", str(bags / "test.mcap")]) == 0
    text = capsys.readouterr().out
    assert "one step (box" in text and "finger in predicted object" in text


def test_paper_variant_from_the_command_line(tmp_path, bags, capsys) -> None:
    model = tmp_path / "p.npz"
    assert main(["train", "--predictor", "KDEF-GA", "--bandwidths", "rule-of-thumb", "--contact-constraint", "off",
                 "--data", str(bags / "train.mcap"), "--out", str(model), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["bandwidths"]["mode"] == "rule-of-thumb" and doc["bandwidths"]["selection"] is None
    assert all(v == 1.0 for sc in doc["bandwidths"]["scales"].values() for v in sc.values())


@pytest.mark.parametrize(("args", "msg"), [(["--steps", "0"], "--steps: must be in"),
                                           (["--split", "nan"], "--split: must be in")])
def test_diagnose_refuses_bad_arguments(tmp_path, bags, capsys, args, msg) -> None:
    model = tmp_path / "s.npz"
    assert main(["train", "--predictor", "static", "--data", str(bags / "train.mcap"), "--out", str(model)]) == 0
    capsys.readouterr()
    assert main(["diagnose", "--model", str(model), "--data", str(bags / "test.mcap"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]
