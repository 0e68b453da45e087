"""Episodes: validation names the field; resampling with slerp."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import interpolate_poses, make_episode, resample
from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import Box


def arrays(n: int = 11) -> dict[str, np.ndarray]:
    t = np.linspace(0.0, 1.0, n)
    q = Rotation.from_euler("z", np.linspace(0, 1.0, n)[:, None]).as_quat()
    return {
        "stamps": t,
        "finger_pos": np.column_stack([t, np.zeros(n), np.full(n, 0.05)]),
        "finger_quat": np.tile([0, 0, 0, 1.0], (n, 1)),
        "object_pos": np.column_stack([t * 0.5, np.zeros(n), np.full(n, 0.075)]),
        "object_quat": q,
    }


def build(**over: object) -> object:
    a = arrays()
    a.update(over)  # type: ignore[arg-type]
    return make_episode(**a, object_id="box", shape=Box(), kind="forward")  # type: ignore[arg-type]


def test_valid_episode() -> None:
    ep = build()
    assert ep.n_steps == 10
    assert len(ep.object) == 11 and ep.object.parent == "table" and ep.object.child == "object"


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("stamps", np.r_[0.0, 0.1, 0.1, np.linspace(0.3, 1, 8)], "episode.stamps: duplicate"),
        ("stamps", np.r_[0.0, 0.2, 0.1, np.linspace(0.3, 1, 8)], "episode.stamps: not increasing"),
        ("stamps", np.r_[0.0, np.nan, np.linspace(0.2, 1, 9)], "episode.stamps: contains NaN"),
        ("object_pos", np.full((11, 3), np.nan), "episode.object_pos: contains NaN"),
        ("finger_pos", np.zeros((10, 3)), "episode.finger_pos: length 10 != 11"),
        ("object_quat", np.tile([0, 0, 0, 2.0], (11, 1)), "episode.object_quat: not a unit quaternion"),
        ("finger_quat", np.tile([0, 0, 1.0], (11, 1)), "episode.finger_quat: expected shape"),
    ],
)
def test_validation_names_field(field: str, value: np.ndarray, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        build(**{field: value})


def test_too_few_steps_and_unknown_kind_and_object() -> None:
    a = {k: v[:1] for k, v in arrays().items()}
    with pytest.raises(ValidationError, match="0 steps, at least 2"):
        make_episode(**a, object_id="box", shape=Box())
    with pytest.raises(ValidationError, match="unknown push kind 'sideways'"):
        make_episode(**arrays(), object_id="box", shape=Box(), kind="sideways")
    from pushpredict_core.episode import check_episode

    with pytest.raises(ValidationError, match="unknown object 'box'"):
        check_episode(build(), known_objects={"polyflap"})


def test_resample_slerp_and_linear() -> None:
    ep = build()
    r = resample(ep, rate_hz=25.0)
    assert r.n_steps == 25
    np.testing.assert_allclose(np.diff(r.stamps), 0.04, atol=1e-12)
    # object yaw grows linearly 0..1 rad: slerp about z is exact
    yaw = Rotation.from_quat(r.object_quat).as_euler("xyz")[:, 2]
    np.testing.assert_allclose(yaw, r.stamps, atol=1e-9)
    np.testing.assert_allclose(r.object_pos[:, 0], 0.5 * r.stamps, atol=1e-12)


def test_interpolation_takes_short_arc() -> None:
    q0 = Rotation.from_euler("z", [[0.0]]).as_quat()[0]
    q1 = -Rotation.from_euler("z", [[0.2]]).as_quat()[0]  # same rotation, other sign
    _, q = interpolate_poses([0.0, 1.0], np.zeros((2, 3)), np.vstack([q0, q1]), [0.5])
    assert Rotation.from_quat(q).magnitude()[0] == pytest.approx(0.1, abs=1e-9)


def test_resample_errors() -> None:
    with pytest.raises(ValidationError, match="rate must be positive"):
        resample(build(), rate_hz=0)
    with pytest.raises(ValidationError, match=r"need .* s, episode lasts"):
        resample(build(), rate_hz=15, n_steps=150)


def exact_arrays(n: int = 11) -> dict[str, np.ndarray]:
    """Exact poses that differ from the observed ones of :func:`arrays` (3 mm offset, 2 degrees)."""
    a = arrays(n)
    rot = Rotation.from_euler("x", 2.0, degrees=True) * Rotation.from_quat(a["object_quat"])
    return {"object_pos_exact": a["object_pos"] + [0.003, -0.001, 0.0], "object_quat_exact": rot.as_quat()}


def test_exact_poses_are_kept_and_validated() -> None:
    ep = build(**exact_arrays())
    assert ep.has_exact and ep.ground_truth == "exact"
    np.testing.assert_array_equal(ep.truth_pos, exact_arrays()["object_pos_exact"])
    np.testing.assert_allclose(np.abs(np.sum(ep.truth_quat * exact_arrays()["object_quat_exact"], axis=1)), 1.0)
    assert not np.allclose(ep.truth_pos, ep.object_pos)
    plain = build()
    assert not plain.has_exact and plain.ground_truth == "observed" and plain.truth_pos is plain.object_pos
    stripped = ep.observed_only()
    assert stripped.object_pos_exact is None and stripped.object_quat_exact is None
    np.testing.assert_array_equal(stripped.object_pos, ep.object_pos)
    # a prediction put in as the object poses is not the exact truth any more
    assert not ep.with_object(ep.object_pos, ep.object_quat).has_exact


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"object_quat_exact": None}, "give both or neither"),
        ({"object_pos_exact": np.zeros((10, 3))}, "object_pos_exact: length 10 != 11"),
        ({"object_pos_exact": np.full((11, 3), np.inf)}, "object_pos_exact: contains NaN or inf"),
        ({"object_quat_exact": np.tile([0, 0, 0, 2.0], (11, 1))}, "object_quat_exact: not a unit quaternion"),
        ({"object_quat_exact": np.tile([0, 0, 0, 1.0], (9, 1))}, "object_quat_exact: length 9 != 11"),
    ],
)
def test_bad_exact_poses_name_the_field(over: dict[str, np.ndarray | None], match: str) -> None:
    a: dict[str, np.ndarray | None] = dict(exact_arrays())
    a.update(over)
    with pytest.raises(ValidationError, match=match):
        build(**a)


def test_resample_carries_exact_poses() -> None:
    ex = exact_arrays()
    ep = build(**ex)
    r = resample(ep, 7.0)
    assert r.has_exact and r.n_steps == 7
    want_p, want_q = interpolate_poses(arrays()["stamps"], ex["object_pos_exact"], ex["object_quat_exact"], r.stamps)
    np.testing.assert_allclose(r.object_pos_exact, want_p, atol=1e-12)
    np.testing.assert_allclose(r.object_quat_exact, want_q, atol=1e-12)
    assert not resample(build(), 7.0).has_exact
