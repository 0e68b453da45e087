"""Bags: round trips through rosbags, segmentation, bad files, atomic writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import Episode, interpolate_poses, make_episode
from pushpredict_core.errors import BagError, ValidationError
from pushpredict_core.shapes import Box, Polyflap
from pushpredict_data.bags import (
    BagWriter,
    bag_info,
    read_episodes,
    write_episodes,
)
from pushpredict_data.names import FINGER_POSE, OBJECT_POSE_EXACT


def episode(seed: int, n: int = 20, t0: float = 0.0, obj: str = "box") -> Episode:
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / 15.0
    return make_episode(
        t,
        rng.normal(size=(n, 3)),
        Rotation.random(n, rng=rng).as_quat(),
        rng.normal(size=(n, 3)),
        Rotation.random(n, rng=rng).as_quat(),
        object_id=obj,
        shape=Box() if obj == "box" else Polyflap(fold_angle=1.2),
        kind="forward",
        params={"seed": seed},
        source="test",
    )


def assert_same(a: Episode, b: Episode) -> None:
    np.testing.assert_allclose(a.stamps, b.stamps, atol=1e-9)
    for f in ("finger_pos", "finger_quat", "object_pos", "object_quat"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert (a.object_id, a.kind, a.params, a.source) == (b.object_id, b.kind, b.params, b.source)
    assert a.shape.to_dict() == b.shape.to_dict()


@pytest.mark.parametrize(("name", "storage"), [("d.mcap", "mcap"), ("dir_bag", "mcap"), ("sq_bag", "sqlite3")])
def test_round_trip(tmp_path: Path, name: str, storage: str) -> None:
    eps = [episode(1), episode(2, t0=0.0, obj="polyflap"), episode(3, n=5, t0=100.0)]
    out = tmp_path / name
    assert write_episodes(out, eps, storage=storage) == 3
    back = read_episodes(out)
    assert len(back) == 3
    for a, b in zip(eps, back, strict=True):
        assert_same(a, b)  # overlapping stamps were shifted in the bag and restored
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary left behind


def test_info(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    write_episodes(out, [episode(1), episode(2, obj="polyflap")])
    info = bag_info(out)
    assert info["episodes"] == 2 and info["objects"] == {"box": 1, "polyflap": 1}
    assert info["steps"]["total"] == 38 and info["rate_hz"]["median"] == pytest.approx(15.0)
    assert info["topics"][FINGER_POSE]["messages"] == 40


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError), BagWriter(out) as w:
        w.write_episode(episode(1))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_unfinished_episode_is_dropped(tmp_path: Path) -> None:
    """A recording killed mid-push: the complete episodes survive, the partial one is ignored."""
    out = tmp_path / "x.mcap"
    with BagWriter(out) as w:
        w.write_episode(episode(1))
        w._write(
            "/pushpredict/episode",
            50.0,
            w._ts.types["std_msgs/msg/String"](
                data='{"event": "start", "episode": 1, "object_id": "box", "shape": {"kind": "box"}}'
            ),
        )
    assert len(read_episodes(out)) == 1


def test_bad_bags(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="no such file"):
        read_episodes(tmp_path / "missing.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not a bag" * 10)
    with pytest.raises(BagError, match=r"not a readable rosbag2 bag|truncated or corrupt"):
        read_episodes(junk)
    good = tmp_path / "good.mcap"
    write_episodes(good, [episode(1), episode(2)])
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(BagError):
        read_episodes(cut)


def test_not_a_pushpredict_bag(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    w = Writer(tmp_path / "other", version=9, storage_plugin=StoragePlugin.MCAP)
    w.open()
    c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
    w.write(c, 1, ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    w.close()
    with pytest.raises(BagError, match="not a pushpredict dataset"):
        read_episodes(tmp_path / "other")


def test_pose_in_wrong_frame(tmp_path: Path) -> None:
    out = tmp_path / "x.mcap"
    with BagWriter(out) as w:
        orig = w._pose_msg

        def camera_frame(t: float, p: np.ndarray, q: np.ndarray) -> object:
            m = orig(t, p, q)
            m.header.frame_id = "camera"
            return m

        w._pose_msg = camera_frame  # type: ignore[method-assign]
        w.write_episode(episode(1))
    with pytest.raises(BagError, match="frame 'camera', expected 'table'"):
        read_episodes(out)


def with_exact(ep: Episode, seed: int) -> Episode:
    """``ep`` with exact poses that differ from its observed ones (a few mm, a few degrees)."""
    rng = np.random.default_rng(seed)
    n = ep.n_steps + 1
    rot = Rotation.from_rotvec(rng.normal(scale=0.05, size=(n, 3))) * Rotation.from_quat(ep.object_quat)
    return make_episode(
        ep.stamps, ep.finger_pos, ep.finger_quat, ep.object_pos, ep.object_quat,
        object_id=ep.object_id, shape=ep.shape, kind=ep.kind, params=ep.params, source=ep.source,
        object_pos_exact=ep.object_pos + rng.normal(scale=0.003, size=(n, 3)), object_quat_exact=rot.as_quat(),
    )


@pytest.mark.parametrize(("name", "storage"), [("d.mcap", "mcap"), ("sq_bag", "sqlite3")])
def test_round_trip_with_exact_poses(tmp_path: Path, name: str, storage: str) -> None:
    eps = [with_exact(episode(1), 11), episode(2, obj="polyflap"), with_exact(episode(3, n=5, t0=100.0), 13)]
    out = tmp_path / name
    write_episodes(out, eps, storage=storage)
    back = read_episodes(out)
    assert [b.ground_truth for b in back] == ["exact", "observed", "exact"]
    for a, b in zip(eps, back, strict=True):
        assert_same(a, b)
        if a.has_exact:
            np.testing.assert_array_equal(a.object_pos_exact, b.object_pos_exact)
            np.testing.assert_array_equal(a.object_quat_exact, b.object_quat_exact)
            assert not np.allclose(b.object_pos_exact, b.object_pos)  # kept apart, not merged
        else:
            assert b.object_pos_exact is None and b.object_quat_exact is None
    info = bag_info(out)
    assert info["exact_poses"] == 2
    assert info["topics"][OBJECT_POSE_EXACT] == {"type": "geometry_msgs/msg/PoseStamped", "messages": 25}


def test_bag_without_exact_topic_reads_as_observed_only(tmp_path: Path) -> None:
    out = tmp_path / "old.mcap"
    write_episodes(out, [episode(1), episode(2)])  # no exact poses: the topic is not written at all
    info = bag_info(out)
    assert OBJECT_POSE_EXACT not in info["topics"] and info["exact_poses"] == 0
    back = read_episodes(out)
    assert all(b.object_pos_exact is None and b.ground_truth == "observed" for b in back)
    # the shipped MIT sample was written before the exact topic existed
    shipped = Path(__file__).resolve().parents[2] / "bags" / "mit-abs-sample.mcap"
    assert OBJECT_POSE_EXACT not in bag_info(shipped)["topics"]
    mit = read_episodes(shipped)
    assert mit and not any(e.has_exact for e in mit)


def _write_partial_exact(out: Path, ep: Episode, take: slice) -> None:
    """One episode whose exact poses are written at ``ep.stamps[take]`` only (unsynchronised stream)."""
    keep = {round(float(t) * 1e9) for t in ep.stamps[take]}
    with BagWriter(out) as w:
        write = w._write

        def some_exact(topic: str, t: float, msg: object) -> None:
            if topic != OBJECT_POSE_EXACT or round(t * 1e9) in keep:
                write(topic, t, msg)

        w._write = some_exact  # type: ignore[method-assign]
        w.write_episode(ep)


def test_unsynchronised_exact_poses_are_interpolated_or_rejected(tmp_path: Path) -> None:
    ep = with_exact(episode(4, n=21), 14)
    _write_partial_exact(tmp_path / "half.mcap", ep, slice(0, None, 2))  # every other stamp, both ends kept
    back = read_episodes(tmp_path / "half.mcap")[0]
    want_p, want_q = interpolate_poses(ep.stamps[::2], ep.object_pos_exact[::2], ep.object_quat_exact[::2], ep.stamps)
    np.testing.assert_allclose(back.object_pos_exact, want_p, atol=1e-7)  # stamps stored in ns
    np.testing.assert_allclose(np.abs(np.sum(back.object_quat_exact * want_q, axis=1)), 1.0, atol=1e-7)
    np.testing.assert_array_equal(back.object_pos_exact[::2], ep.object_pos_exact[::2])
    _write_partial_exact(tmp_path / "short.mcap", ep, slice(0, 10))  # stops half-way through the push
    with pytest.raises(ValidationError, match=r"episode 0: exact object poses cover 0\.000\.\.0\.600 s"):
        read_episodes(tmp_path / "short.mcap")
