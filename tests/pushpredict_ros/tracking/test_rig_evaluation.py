"""The pose tracker on frames rendered by the PyBullet rig, against the simulator's poses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pushpredict.cli import main as cli_main
from pushpredict_core.errors import ValidationError
from pushpredict_ros.tracking.evaluate import (
    FrameOutcome,
    evaluate_on_rig,
    scripted_loss_case,
    tracked_dataset,
    tracked_episode,
)
from pushpredict_ros.tracking.filter import TrackState
from pushpredict_ros.tracking.markers import rig_layout


@pytest.mark.parametrize("object_id", ["box", "cylinder", "polyflap"])
def test_rig_push_meets_accuracy_targets(object_id):
    # two pushes, 640x480, 3 Hz (31 frames each, every one at a record instant with an exact pose)
    res = evaluate_on_rig(object_id, 2, 0, width=640, height=480, rate_hz=3.0, scripted=False)
    # the cylinder rolls out of the view in the last second: those frames are lost, not scored
    assert res["frames"] == 62 and res["frames_scored"] >= 52
    assert res["frames_with_pose"] == res["frames_scored"] and res["losses"] <= 2
    assert res["position_mm"]["median"] <= 2.0
    assert res["rotation_deg"]["median"] <= 0.5
    assert math.isfinite(res["position_mm"]["p95"]) and math.isfinite(res["rotation_deg"]["p95"])
    # The issue bounds the medians and asks for the p95 to be reported; this is a sanity bound.
    # The polyflap's tail is wider (3-push p95 6.4 mm): in some views only one plate's marker shows.
    assert res["position_mm"]["p95"] <= (10.0 if object_id == "polyflap" else 5.0)
    # The frame-rate target (> 30 fps) is a benchmark's, bench/bench_tracker.py, not a timed
    # test's: on the 2-core CI, with the other test worker busy, this measured 21 fps once
    # (landing CI run of 2026-12-21). Here only that a rate was measured.
    assert math.isfinite(res["tracker_fps"]) and res["tracker_fps"] > 0.0


def test_scripted_leave_view_and_occlusion_is_detected_and_reacquired():
    res = scripted_loss_case("box", 3, width=320, height=240)
    ph = res["phases"]
    assert res["loss_detected"]
    for hidden in ("out_of_view", "occluded"):
        assert ph[hidden]["first_lost"] == 0  # lost from the first hidden frame on
        assert set(ph[hidden]["states"]) == {"lost"}
        assert ph[hidden]["reasons"] == ["no marker visible"]
    for back in ("returned", "unoccluded"):
        assert ph[back]["first_pose"] is not None and ph[back]["first_pose"] <= 2  # within 3 frames
        assert ph[back]["states"][ph[back]["first_pose"]] == "reacquired"
        assert ph[back]["states"][-1] == "tracking"
    assert res["reacquired_within"] <= 2
    assert res["losses"] == 2 and res["reacquisitions"] == 2
    assert res["position_mm"]["median"] <= 3.0  # 320x240: half the pixels of the target setting


def test_rig_layout_matches_rig_markers():
    from rig_sim.camera import marker_layout
    from rig_sim.world import load_world

    shape = load_world().object("box").shape
    layout = rig_layout("box")
    ref = marker_layout(shape)
    assert layout.ids == tuple(m.id for m in ref)
    for spec, m in zip(layout.markers, ref, strict=True):
        np.testing.assert_allclose(spec.corners_in_object(), m.corners(), atol=1e-12)


def test_tracked_episode_fills_lost_frames_by_interpolation():
    from rig_sim.dataset import simulate_pushes

    ep = simulate_pushes("box", "forward", 1, 5, ground_truth=True)[0]
    frames = []
    for k, t in enumerate(ep.stamps):
        lost = 40 <= k < 45
        pose = None if lost else (ep.object_pos[k] + [0.001, 0.0, 0.0], ep.object_quat[k])
        frames.append(FrameOutcome(float(t), TrackState.LOST if lost else TrackState.TRACKING, 0.0,
                                   math.nan, math.nan, 0 if lost else 2, "", pose))
    out = tracked_episode(ep, frames)
    assert out is not None
    np.testing.assert_array_equal(out.finger_pos, ep.finger_pos)
    keep = np.r_[0:40, 45:ep.stamps.shape[0]]
    np.testing.assert_allclose(out.object_pos[keep], ep.object_pos[keep] + [0.001, 0, 0], atol=1e-12)
    # lost frames: linear in time between frames 39 and 45 (brute-force reference)
    for k in range(40, 45):
        a = (ep.stamps[k] - ep.stamps[39]) / (ep.stamps[45] - ep.stamps[39])
        ref = (1 - a) * ep.object_pos[39] + a * ep.object_pos[45] + [0.001, 0, 0]
        np.testing.assert_allclose(out.object_pos[k], ref, atol=1e-12)
    assert out.params["object_pose_source"] == "tracker"
    assert out.params["tracked_fraction"] == pytest.approx(1 - 5 / ep.stamps.shape[0])
    # too few tracked frames: dropped
    few = [f if k < 10 else FrameOutcome(f.stamp, TrackState.LOST, 0.0, math.nan, math.nan, 0, "", None)
           for k, f in enumerate(frames)]
    assert tracked_episode(ep, few) is None


def test_tracked_dataset_replaces_object_poses_only():
    tracked, truth = tracked_dataset("box", 1, 4, width=320, height=240, with_truth=True)
    assert len(tracked) == len(truth) == 1
    a, b = tracked[0], truth[0]
    np.testing.assert_array_equal(a.stamps, b.stamps)
    np.testing.assert_array_equal(a.finger_pos, b.finger_pos)
    err = np.linalg.norm(a.object_pos - b.object_pos, axis=1)
    assert np.median(err) < 3e-3 and err.max() < 1.5e-2
    assert not np.array_equal(a.object_pos, b.object_pos)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"object_id": "teapot"}, "object: 'teapot' unknown"),
        ({"pushes": 0}, "pushes: must be a positive integer"),
        ({"width": 10}, "width: must be an integer"),
        ({"rate_hz": 7.0}, "rate_hz: 7 Hz does not divide the physics rate"),
        ({"rate_hz": -1.0}, r"rate_hz: must be a number in \(0, 240\]"),
    ],
)
def test_evaluate_on_rig_rejects_bad_arguments(kwargs, match):
    args = {"object_id": "box", "pushes": 1, "seed": 0} | kwargs
    with pytest.raises(ValidationError, match=match):
        evaluate_on_rig(args.pop("object_id"), args.pop("pushes"), args.pop("seed"), **args)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--object", "teapot"], "--object 'teapot' unknown"),
        (["--object", "box", "--pushes", "0"], "--pushes must be positive"),
        (["--object", "box", "--rate", "0"], "--rate must be in"),
        (["--object", "box", "--refinement", "none"], "--refinement 'none' unknown"),
    ],
)
def test_cli_rejects_bad_arguments(argv, match, capsys):
    assert cli_main(["evaluate-tracker", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err


def test_cli_prints_statistics(capsys):
    assert cli_main(["evaluate-tracker", "--object", "box", "--pushes", "1", "--width", "320",
                     "--height", "240", "--rate", "1.5", "--no-scripted", "--json"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 16 and res["object"] == "box"
    assert {"median", "p95"} <= set(res["position_mm"]) and res["tracker_fps"] > 0
