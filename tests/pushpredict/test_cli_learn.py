"""pushpredict train / predict / evaluate on bags written into tmp_path."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pushpredict_core"))
from sliding_block import sliding_episodes

from pushpredict.cli import main
from pushpredict_data.bags import write_episodes

ALL = ("KDEF-G", "KDEF-GA", "KDEF-GAE", "KDE-GA", "KDE-GAE", "static", "attached")


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("bags")
    write_episodes(d / "train.mcap", sliding_episodes(25, 41, 20))
    write_episodes(d / "test.mcap", sliding_episodes(3, 42, 20))
    other = [replace(e, object_id="box2") for e in sliding_episodes(2, 43, 20)]
    write_episodes(d / "other.mcap", other)
    return d


@pytest.mark.parametrize("name", ALL)
def test_train_predict_evaluate(tmp_path, bags, capsys, name) -> None:
    model = tmp_path / "m.npz"
    extra = ["--param", "quat", "--H", "0.5", "--set", "generations=5"] if name.startswith("KDE") else []
    assert main(["train", "--predictor", name, *extra, "--seed", "1", "--data", str(bags / "train.mcap"),
                 "--out", str(model)]) == 0
    capsys.readouterr()
    assert main(["predict", "--model", str(model), "--data", str(bags / "test.mcap"), "--json"]) == 0
    pred = json.loads(capsys.readouterr().out)
    assert len(pred["episodes"]) == 3
    assert len(pred["episodes"][0]["object_pos"]) == 21 and len(pred["episodes"][0]["object_quat"][0]) == 4
    assert main(["evaluate", "--model", str(model), "--data", str(bags / "test.mcap"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("E_av_norm", "E_av_norm_se", "E_f_norm", "E_f_norm_se", "E_av", "E_f", "episodes"):
        assert key in res
    assert res["episodes"] == 3 and res["predictor"] == name
    if name == "static":
        assert res["E_av_norm"] <= 1.0 + 1e-9  # E_t = R_t, divided by max(R_t, r_min)
    if name == "KDEF-GA":
        assert res["E_av_norm"] < res["baselines"]["static"]["E_av_norm"]


def test_predict_is_reproducible(tmp_path, bags, capsys) -> None:
    model = tmp_path / "m.npz"
    main(["train", "--predictor", "KDEF-GA", "--set", "generations=4", "--data", str(bags / "train.mcap"),
          "--out", str(model)])
    capsys.readouterr()
    outs = []
    for _ in range(2):
        main(["predict", "--model", str(model), "--data", str(bags / "test.mcap"), "--json"])
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1]


def test_errors(tmp_path, bags, capsys) -> None:
    model = tmp_path / "m.npz"
    assert main(["train", "--predictor", "KDEF-GA", "--H", "0", "--data", str(bags / "train.mcap"),
                 "--out", str(model)]) == 2
    assert "H: must be positive" in capsys.readouterr().err
    assert main(["train", "--predictor", "static", "--data", str(bags / "train.mcap"), "--out", str(model)]) == 0
    capsys.readouterr()
    assert main(["evaluate", "--model", str(model), "--data", str(bags / "other.mcap")]) == 2
    err = capsys.readouterr().err
    assert "object 'box2' but the model is for object 'box'" in err
    bad = tmp_path / "bad.npz"
    bad.write_text("not a model")
    assert main(["predict", "--model", str(bad), "--data", str(bags / "test.mcap")]) == 2
    assert "not a model file" in capsys.readouterr().err
    assert main(["train", "--predictor", "static", "--set", "nokey", "--data", str(bags / "train.mcap"),
                 "--out", str(model)]) == 2
    assert "--set: expected KEY=JSON" in capsys.readouterr().err


def test_train_takes_the_finger_radius_of_the_data(tmp_path, bags, capsys) -> None:
    """Learners default to the rig's 15 mm finger; on pushes recorded with another (the MIT rod,
    4.7 mm, kept in the episodes' params) `train` uses the recording's unless told otherwise."""
    from pushpredict_core.features import DEFAULT_FINGER_RADIUS
    from pushpredict_core.modelfile import load_model

    eps = sliding_episodes(3, 44, 10)
    rod = [replace(e, params={**e.params, "finger_radius": 0.0047}) for e in eps]
    mixed = [rod[0], replace(eps[1], params={**eps[1].params, "finger_radius": 0.01}), rod[2]]
    for name, e in (("rod", rod), ("plain", [replace(x, params={}) for x in eps]), ("mixed", mixed)):
        write_episodes(tmp_path / f"{name}.mcap", e)

    def train(bag: str, *extra: str) -> float:
        out = tmp_path / "m.npz"
        assert main(["train", "--predictor", "attached", *extra, "--data", str(tmp_path / bag), "--out", str(out),
                     "--json"]) == 0
        radius = json.loads(capsys.readouterr().out)["finger_radius"]
        assert load_model(out)[0].finger_radius == radius
        return float(radius)

    assert train("rod.mcap") == 0.0047
    assert train("rod.mcap", "--finger-radius", "0.01") == 0.01
    assert train("plain.mcap") == DEFAULT_FINGER_RADIUS
    assert train("mixed.mcap") == DEFAULT_FINGER_RADIUS  # no single radius in the data
    assert main(["train", "--predictor", "attached", "--data", str(tmp_path / "rod.mcap"), "--out",
                 str(tmp_path / "m.npz")]) == 0
    assert "finger radius 4.7 mm (from the data)" in capsys.readouterr().out
