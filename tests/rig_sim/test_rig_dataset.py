"""Dataset generation: protocol invariants, determinism across job counts, bags."""

from __future__ import annotations

import numpy as np
import pytest

from pushpredict_core.errors import ValidationError
from pushpredict_data.bags import read_episodes, write_episodes
from rig_sim.dataset import PushOptions, simulate_push, simulate_pushes

ARRAYS = (
    "stamps",
    "finger_pos",
    "finger_quat",
    "object_pos",
    "object_quat",
    "object_pos_exact",
    "object_quat_exact",
)


@pytest.mark.parametrize(
    ("object_id", "kind"),
    [
        ("box", "forward"),
        ("cylinder", "forward"),
        ("polyflap", "forward"),
        ("polyflap", "backward"),
        ("double_cylinder", "forward"),
        ("polyflap", "down"),
        ("box", "backward"),
    ],
)
def test_episode_protocol_and_no_penetration(world, object_id, kind):
    res = simulate_push(
        object_id, kind, 11, world, PushOptions(ground_truth=True), keep_recording=True
    )
    ep, rec = res.episode, res.recording
    assert ep.n_steps == 150 and ep.stamps[-1] == pytest.approx(10.0)
    assert res.penetration_max < 0.003
    # finger still for 1 s at the start and the end (15 samples), moving in between
    still0 = np.linalg.norm(rec.commanded[:16] - rec.commanded[0], axis=1)
    still1 = np.linalg.norm(rec.commanded[-16:] - rec.commanded[-1], axis=1)
    assert still0.max() == 0.0 and still1.max() == 0.0
    assert np.linalg.norm(rec.commanded[17] - rec.commanded[16]) > 0
    if kind != "down":
        assert 0.20 - 1e-9 <= ep.params["push_length"] <= 0.30 + 1e-9
    # the object starts at rest on the table (object frame origin at its resting height)
    assert ep.object_pos[0, 2] == pytest.approx(rec.object_pos[0, 2])


def _rotvec_errors(noisy_quat: np.ndarray, exact_quat: np.ndarray) -> np.ndarray:
    """(N, 3) table-frame rotation vectors of ``noisy * exact^-1`` (rad)."""
    from scipy.spatial.transform import Rotation

    return (Rotation.from_quat(noisy_quat) * Rotation.from_quat(exact_quat).inv()).as_rotvec()


def test_episodes_keep_exact_poses_beside_the_noisy_ones(world):
    res = simulate_push("box", "forward", 3, world, keep_recording=True)
    ep, rec = res.episode, res.recording
    truth = simulate_push("box", "forward", 3, world, PushOptions(ground_truth=True)).episode
    np.testing.assert_array_equal(ep.finger_pos, truth.finger_pos)
    np.testing.assert_allclose(ep.object_pos_exact, rec.object_pos, atol=0)
    np.testing.assert_allclose(ep.object_pos_exact, truth.object_pos, atol=0)
    np.testing.assert_allclose(truth.object_pos_exact, truth.object_pos, atol=0)
    assert ep.ground_truth == "exact" and ep.params["noise_model"] == "tracker"
    assert truth.params["noise_model"] == "none"
    # default (tracker) noise: sub-millimetre, 0.25 mm / 0.1 deg per axis in total
    err = ep.object_pos - ep.object_pos_exact
    assert 5e-5 < err.std() < 6e-4 and np.abs(err).max() < 3e-3
    ang = np.degrees(_rotvec_errors(ep.object_quat, ep.object_quat_exact))
    assert 0.02 < ang.std() < 0.3


def test_independent_noise_model_is_the_old_2mm_1deg(world):
    from dataclasses import replace

    w = replace(world, noise=replace(world.noise, model="independent"))
    ep = simulate_push("box", "forward", 3, w).episode
    err = ep.object_pos - ep.object_pos_exact
    assert 0.0017 < err.std() < 0.0023  # 453 draws of 2 mm
    ang = np.degrees(_rotvec_errors(ep.object_quat, ep.object_quat_exact))
    assert 0.85 < np.sqrt(np.mean(ang**2)) < 1.15  # 1 degree per axis
    # independent per frame: consecutive errors uncorrelated
    x = err - err.mean(axis=0)
    lag1 = float(np.sum(x[1:] * x[:-1]) / np.sum(x * x))
    assert abs(lag1) < 0.15


def test_same_seed_identical_for_any_jobs(world, tmp_path):
    a = simulate_pushes("box", "forward", 4, 7, world, jobs=1)
    b = simulate_pushes("box", "forward", 4, 7, world, jobs=2)
    c = simulate_pushes("box", "forward", 4, 8, world, jobs=1)
    for ea, eb in zip(a, b, strict=True):
        for name in ARRAYS:
            np.testing.assert_array_equal(getattr(ea, name), getattr(eb, name))
        assert ea.params == eb.params
    assert not np.array_equal(a[0].object_pos, c[0].object_pos)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    pa, pb = (
        tmp_path / "a" / "push.mcap",
        tmp_path / "b" / "push.mcap",
    )  # the bag stores its own name
    write_episodes(pa, a)
    write_episodes(pb, b)
    assert pa.read_bytes() == pb.read_bytes()
    back = read_episodes(pa)
    for ea, eb in zip(a, back, strict=True):
        for name in ARRAYS:
            np.testing.assert_allclose(getattr(ea, name), getattr(eb, name), atol=1e-12)


def test_fold_angle_range_varies_the_polyflap(world):
    eps = simulate_pushes("polyflap", "down", 2, 5, world, fold_angle_range=(60.0, 120.0))
    folds = [e.params["fold_angle_deg"] for e in eps]
    assert all(60.0 <= f <= 120.0 for f in folds) and folds[0] != folds[1]
    assert eps[0].shape.fold_angle == pytest.approx(np.radians(folds[0]))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"object_id": "teapot"}, "unknown object 'teapot'"),
        ({"n": 0}, "pushes must be a positive integer"),
        ({"jobs": 0}, "jobs must be a positive integer"),
        ({"kind": "sideways"}, "push kind 'sideways' unknown"),
        ({"fold_angle_range": (60.0, 120.0)}, "polyflap only"),
        (
            {"object_id": "polyflap", "fold_angle_range": (120.0, 60.0)},
            "fold-angle-range must satisfy",
        ),
    ],
)
def test_bad_requests_raise(world, kwargs, match):
    args = {"object_id": "box", "kind": "forward", "n": 1, "seed": 0, "world": world, "jobs": 1}
    args.update(kwargs)
    with pytest.raises(ValidationError, match=match):
        simulate_pushes(
            args.pop("object_id"), args.pop("kind"), args.pop("n"), args.pop("seed"), **args
        )
