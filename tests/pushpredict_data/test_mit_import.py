"""MIT MCube importer: real sample, duplicate stamps, yaw wraps, bad files."""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ImportDataError
from pushpredict_data.mit_import import import_file, import_folder, load_meshes, parse_name

NAME = "motion_surface=abs_shape=rect1_a=0_v=10_i=0.000_s=0.000_t=0.000.h5"


def write_h5(path: Path, tip: np.ndarray | None, obj: np.ndarray | None) -> None:
    with h5py.File(path, "w") as f:
        if tip is not None:
            f["tip_pose"] = tip
        if obj is not None:
            f["object_pose"] = obj
        f["ft_wrench"] = np.zeros((3, 4))


def synthetic(n: int = 200, yaw_jump: bool = False) -> tuple[np.ndarray, np.ndarray]:
    t = 1.46e9 + np.linspace(0.0, 1.0, n)
    yaw = np.linspace(3.0, 3.4, n)
    if yaw_jump:
        yaw = np.where(yaw > np.pi, yaw - 2 * np.pi, yaw)
    obj = np.column_stack([t, 0.1 * (t - t[0]), np.zeros(n), yaw])
    tip = np.column_stack([t + 0.003, 0.1 * (t - t[0]) - 0.05, np.zeros(n), np.zeros(n)])
    return tip, obj


def test_real_sample(mit_dir: Path) -> None:
    eps = import_folder(mit_dir)
    assert len(eps) == 12
    assert {e.object_id for e in eps} == {"rect1", "ellip1", "ellip3", "hex"}
    for e in eps:
        assert np.allclose(np.diff(e.stamps), 1 / 15.0)
        assert np.allclose(e.object_pos[:, 2], e.object_pos[0, 2])  # planar
        # the pusher ends up close to the object it pushes (within ~15 cm)
        assert np.linalg.norm(e.finger_pos[-1, :2] - e.object_pos[-1, :2]) < 0.15
        tilt = Rotation.from_quat(e.object_quat).as_euler("xyz")[:, :2]
        np.testing.assert_allclose(tilt, 0.0, atol=1e-9)
        assert e.kind == "real" and e.params["shape"] == e.object_id and e.params["v"] > 0


def test_parse_name() -> None:
    p = parse_name("motion_surface=abs_shape=ellip1_a=0_v=100_i=0.000_s=0.075_t=0.349.h5")
    assert p == {"motion_surface": "abs", "shape": "ellip1", "a": 0.0, "v": 100.0, "i": 0.0, "s": 0.075, "t": 0.349}


def test_yaw_wrap_and_duplicates(tmp_path: Path, mit_dir: Path) -> None:
    tip, obj = synthetic(yaw_jump=True)
    obj = np.insert(obj, 50, obj[50], axis=0)  # a duplicate stamp
    f = tmp_path / NAME
    write_h5(f, tip, obj)
    ep = import_file(f, load_meshes(mit_dir.parents[1] / "obj"))
    yaw = np.unwrap(Rotation.from_quat(ep.object_quat).as_euler("xyz")[:, 2])
    assert np.all(np.abs(np.diff(yaw)) < 0.05)  # no 2 pi jump
    # 0.4 rad over 1 s at 15 Hz, linear
    np.testing.assert_allclose(np.diff(yaw), 0.4 / 15, rtol=1e-5)  # stamps near 1.46e9 s carry ~1e-7 s rounding


@pytest.mark.parametrize(
    ("tip_none", "obj_bad", "match"),
    [(True, None, "missing dataset 'tip_pose'"), (False, "nan", "contains NaN"), (False, "short", "shape")],
)
def test_bad_h5(tmp_path: Path, mit_dir: Path, tip_none: bool, obj_bad: str | None, match: str) -> None:
    tip, obj = synthetic()
    if obj_bad == "nan":
        obj[10, 1] = np.nan
    if obj_bad == "short":
        obj = obj[:, :3]
    write_h5(tmp_path / NAME, None if tip_none else tip, obj)
    with pytest.raises(ImportDataError, match=match):
        import_file(tmp_path / NAME, load_meshes(mit_dir.parents[1] / "obj"))


def test_bad_folders(tmp_path: Path, mit_dir: Path) -> None:
    with pytest.raises(ImportDataError, match=r"no \.h5 files"):
        import_folder(tmp_path)
    with pytest.raises(ImportDataError, match="not a folder"):
        import_folder(tmp_path / "nope")
    src = tmp_path / "a" / "b"
    src.mkdir(parents=True)
    shutil.copy(next(mit_dir.glob("*.h5")), src)
    with pytest.raises(ImportDataError, match="mesh folder not found"):
        import_folder(src)
    (tmp_path / "x.h5").write_bytes(b"garbage")
    with pytest.raises(ImportDataError, match="not a readable HDF5"):
        import_file(tmp_path / "x.h5", load_meshes(mit_dir.parents[1] / "obj"))


def test_meshes_are_turned_into_the_motion_capture_frame(mit_dir) -> None:
    """The recorded pusher stays outside the imported meshes: with the OBJ frames as shipped it lies
    up to 11 mm inside ellip3 and hex (see pushpredict_data/mit_import.py)."""
    from pushpredict_core.diagnostics import penetration_depths
    from pushpredict_data.mit_import import TIP_RADIUS_M

    eps = import_folder(mit_dir, mesh_dir=mit_dir.parents[1] / "obj")
    by: dict[str, list[np.ndarray]] = {}
    for e in eps:
        by.setdefault(e.object_id, []).append(
            penetration_depths(e.shape, e.finger_pos, e.object_pos, e.object_quat, TIP_RADIUS_M))
    assert set(by) == {"ellip1", "ellip3", "hex", "rect1"}
    for obj, ds in by.items():
        d = np.concatenate(ds)
        assert np.median(d) < 1.5e-3 and d.max() < 2.5e-3, (obj, np.median(d), d.max())  # unturned: 11 mm
