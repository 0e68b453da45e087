"""Node parameters: one frozen config per node, run-time changes checked, typos refused."""

from __future__ import annotations

import subprocess
from dataclasses import FrozenInstanceError
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from pushpredict_core.errors import ValidationError
from pushpredict_ros.params import check_count, check_number, unknown_overrides, unknown_parameters_message
from pushpredict_ros.recorder import Recorder, RecorderConfig
from pushpredict_ros.trainer import Trainer, TrainerConfig

if TYPE_CHECKING:
    from rclpy.context import Context


def test_config_is_frozen_and_refuses_unknown_keys() -> None:
    cfg = RecorderConfig().check()
    with pytest.raises(FrozenInstanceError):
        cfg.rate = 30.0  # type: ignore[misc]
    with pytest.raises(ValidationError, match=r"unknown parameter\(s\) \['sttle_timeout'\]"):
        RecorderConfig.from_values({"sttle_timeout": 3.0})
    assert RecorderConfig.runtime() == {"object_id", "kind", "source", "settle_timeout"}
    assert TrainerConfig.runtime() == {"object_id", "retrain_every", "min_episodes", "notify_predictor"}
    assert TrainerConfig.from_values({"predictors": ["static", ""], "bags": []}).predictors == ("static", "")


@pytest.mark.parametrize(("values", "match"), [
    ({"rate": 0.0}, r"rate: must be a number in \(0, 1000\], got 0.0"),
    ({"rate": float("nan")}, r"rate: must be a number in \(0, 1000\]"),
    ({"settle_timeout": 1e308}, r"settle_timeout: must be a number in \(0, 600\]"),
    ({"buffer_seconds": -1.0}, r"buffer_seconds: must be a number in \(0, 3600\]"),
    ({"kind": "sideways"}, "kind: 'sideways' unknown"),
    ({"dataset_dir": ""}, "dataset_dir: must name a folder"),
])
def test_recorder_config_checks(values: dict[str, object], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        RecorderConfig.from_values(values)


def test_number_checks() -> None:
    assert check_number("x", 2, 0.0, 5.0) == 2.0
    assert check_count("n", 3, 1, 3) == 3
    for bad in (True, "1", 6.0, -0.1):
        with pytest.raises(ValidationError, match="x: must be a number in"):
            check_number("x", bad, 0.0, 5.0)
    for bad in (0, 1.5, False, 4):
        with pytest.raises(ValidationError, match=r"n: must be a whole number in \[1, 3\]"):
            check_count("n", bad, 1, 3)


def _set(node: object, name: str, value: object) -> tuple[bool, str]:
    from rclpy.parameter import Parameter

    res = node.set_parameters([Parameter(name, value=value)])[0]  # type: ignore[attr-defined]
    return bool(res.successful), str(res.reason)


def test_recorder_run_time_changes(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    rec = Recorder(parameter_overrides=[Parameter("dataset_dir", value=str(tmp_path))], context=rclpy_context)
    try:
        assert rec.config.dataset_dir == str(tmp_path) and rec.settle_timeout == 5.0
        ok, _ = _set(rec, "settle_timeout", 2.0)
        assert ok and rec.settle_timeout == 2.0 and rec.config.settle_timeout == 2.0
        ok, _ = _set(rec, "kind", "forward")
        assert ok and rec.kind == "forward"
        ok, why = _set(rec, "kind", "sideways")
        assert not ok and "parameter kind: 'sideways' unknown" in why and rec.kind == "forward"
        ok, why = _set(rec, "settle_timeout", -1.0)
        assert not ok and "settle_timeout: must be a number" in why and rec.settle_timeout == 2.0
        # read at start-up: refused, not silently ignored
        ok, why = _set(rec, "dataset_dir", str(tmp_path / "other"))
        assert not ok and "read-only" in why and rec.config.dataset_dir == str(tmp_path)
        ok, why = _set(rec, "rate", 30.0)
        assert not ok and "read-only" in why and rec.rate == 15.0
    finally:
        rec.destroy_node()


def test_trainer_run_time_changes(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    tr = Trainer(
        parameter_overrides=[
            Parameter("model_dir", value=str(tmp_path / "models")),
            Parameter("dataset_dir", value=str(tmp_path / "dataset")),
            Parameter("predictors", value=["static"]),
            Parameter("notify_predictor", value=False),
        ],
        context=rclpy_context,
    )
    try:
        assert tr.predictors == ["static"] and tr.retrain_every == 5 and not tr.notify
        ok, _ = _set(tr, "retrain_every", 3)
        assert ok and tr.retrain_every == 3
        ok, why = _set(tr, "min_episodes", 0)
        assert not ok and "parameter min_episodes: must be a whole number in [1, " in why and tr.min_episodes == 2
        ok, why = _set(tr, "predictors", ["KDEF-GA"])
        assert not ok and "read-only" in why and tr.predictors == ["static"]
    finally:
        tr.destroy_node()


def test_unknown_parameter_is_found(rclpy_context: Context, tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    rec = Recorder(
        parameter_overrides=[Parameter("dataset_dir", value=str(tmp_path)), Parameter("sttle_timeout", value=3.0)],
        context=rclpy_context,
    )
    try:
        assert unknown_overrides(rec) == ["sttle_timeout"]
        assert "'sttle_timeout' (did you mean 'settle_timeout'?)" in unknown_parameters_message(rec, ["sttle_timeout"])
    finally:
        rec.destroy_node()


def test_node_with_a_misspelt_parameter_exits_2(python_exe: str, ros_env: dict[str, str], tmp_path: Path) -> None:
    """A typo in a launch file's parameters stops the node with one line, not silently."""
    proc = subprocess.run(
        [python_exe, "-m", "pushpredict_ros.recorder", "--ros-args",
         "-p", f"dataset_dir:={tmp_path}", "-p", "sttle_timeout:=3.0"],
        env=ros_env, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 2, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "node recorder: unknown parameter(s) 'sttle_timeout'" in errors[0]
    assert "did you mean 'settle_timeout'" in errors[0]
    assert "Traceback" not in proc.stderr


def test_trainer_start_removes_generations_a_killed_trainer_left_unfinished(
    rclpy_context: Context, tmp_path: Path
) -> None:
    from rclpy.parameter import Parameter

    models = tmp_path / "models"
    (models / "model_0000").mkdir(parents=True)
    (models / "model_0000" / "static.npz").write_bytes(b"complete")
    partial = models / ".model_0001.k3j2h1"  # save_generation's temporary folder
    partial.mkdir()
    (partial / "static.npz").write_bytes(b"half")
    tr = Trainer(
        parameter_overrides=[
            Parameter("model_dir", value=str(models)),
            Parameter("dataset_dir", value=str(tmp_path / "dataset")),
            Parameter("predictors", value=["static"]),
        ],
        context=rclpy_context,
    )
    try:
        assert not partial.exists()
        assert (models / "model_0000" / "static.npz").read_bytes() == b"complete"
    finally:
        tr.destroy_node()
