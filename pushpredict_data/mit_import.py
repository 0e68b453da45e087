"""Import the MIT MCube planar push sample (Yu et al., IROS 2016) as push episodes.

Each h5 file holds ``tip_pose`` and ``object_pose`` (and ``ft_wrench``), each
``N x 4`` with columns ``[unix time (s), x (m), y (m), yaw (rad)]``, at about
250 Hz, unsynchronised, with duplicate stamps and yaw jumps of ``2 pi``.

Conversion: drop duplicate stamps (keep the last sample of each), sort,
unwrap yaw, take the interval both streams cover, resample both at a fixed
rate (linear in x, y and unwrapped yaw, which is exact slerp about ``z``), and
embed SE(2) in SE(3): ``z`` is the object's half thickness (the mesh rests on
the table ``z = 0``), roll = pitch = 0.  Time stamps start at 0 for each push.

Mesh frame.  The OBJ meshes (and their URDFs) are turned by 90 degrees about ``z``
against the motion-capture frame of ``object_pose``: with the meshes as shipped, the
recorded 4.7 mm pusher lies inside ellip3 by 11 mm on 75 % of its steps and inside
hex by 2.7 mm (median, up to 7.8 mm) on 71 %; turned by ``MESH_YAW_OFFSET_DEG`` the
median depth is 0.0-0.2 mm and the maximum 0.6-1.6 mm on every shape (rect1 and
ellip1 are symmetric under the turn).  :func:`load_meshes` therefore turns every
mesh into the motion-capture frame (checked in tests/pushpredict_data/test_mit_import.py).
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.episode import Episode, make_episode
from pushpredict_core.errors import ImportDataError, PushPredictError
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.shapes import Mesh, load_obj

FloatArray = NDArray[np.float64]
TIP_RADIUS_M = 0.0047  # from the sample's tip.obj (a 4.7 mm radius rod)
#: yaw of the motion-capture object frame in the OBJ mesh frame (see the module docstring)
MESH_YAW_OFFSET_DEG = 90.0


def parse_name(name: str) -> dict[str, Any]:
    """Push parameters from an MIT file name (``shape=``, ``a=``, ``v=`` mm/s, ``i=``, ``s=``, ``t=`` rad)."""
    out: dict[str, Any] = {}
    stem = name[:-3] if name.endswith(".h5") else name
    for part in re.split(r"_(?=(?:motion_surface|shape|a|v|i|s|t)=)", stem):
        if "=" not in part:
            continue
        key, val = part.split("=", 1)
        try:
            out[key] = float(val)
        except ValueError:
            out[key] = val
    return out


def _stream(f: Any, key: str, path: Path) -> FloatArray:
    if key not in f:
        raise ImportDataError(f"{path.name}: missing dataset '{key}'")
    d = np.asarray(f[key][()], dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 4 or d.shape[0] < 2:
        raise ImportDataError(f"{path.name}: dataset '{key}' has shape {d.shape}, expected (N >= 2, 4)")
    if not np.all(np.isfinite(d)):
        raise ImportDataError(f"{path.name}: dataset '{key}' contains NaN or inf")
    # Sort by time, keep the last sample of each duplicated stamp.
    order = np.argsort(d[:, 0], kind="stable")
    d = d[order]
    keep = np.append(np.diff(d[:, 0]) > 0, True)
    d = d[keep]
    if d.shape[0] < 2:
        raise ImportDataError(f"{path.name}: dataset '{key}' has fewer than 2 distinct stamps")
    d[:, 3] = np.unwrap(d[:, 3])
    return d


def _pose3(d: FloatArray, t: FloatArray, z: float) -> tuple[FloatArray, FloatArray]:
    x = np.interp(t, d[:, 0], d[:, 1])
    y = np.interp(t, d[:, 0], d[:, 2])
    yaw = np.interp(t, d[:, 0], d[:, 3])
    pos = np.column_stack([x, y, np.full_like(x, z)])
    quat = Rotation.from_euler("z", yaw[:, None]).as_quat()
    return pos, quat


def import_file(path: str | Path, meshes: dict[str, Mesh], *, rate_hz: float = RECORD_HZ) -> Episode:
    """Convert one MIT h5 file into an :class:`Episode` in the table frame."""
    import h5py

    p = Path(path)
    try:
        with h5py.File(p, "r") as f:
            tip = _stream(f, "tip_pose", p)
            obj = _stream(f, "object_pose", p)
    except OSError as exc:
        raise ImportDataError(f"{p.name}: not a readable HDF5 file ({exc})") from exc
    params = parse_name(p.name)
    shape_name = str(params.get("shape", ""))
    if shape_name not in meshes:
        raise ImportDataError(f"{p.name}: unknown object '{shape_name}' (meshes for {sorted(meshes)})")
    mesh = meshes[shape_name]
    lo, hi = max(tip[0, 0], obj[0, 0]), min(tip[-1, 0], obj[-1, 0])
    if hi - lo < 2.0 / rate_hz:
        raise ImportDataError(f"{p.name}: streams overlap for only {max(hi - lo, 0.0):.3f} s")
    n = math.floor((hi - lo) * rate_hz + 1e-9)
    t = lo + np.arange(n + 1) / rate_hz
    half_z = float(-np.asarray(mesh.vertices)[:, 2].min())
    fp, fq = _pose3(tip, t, half_z)
    op, oq = _pose3(obj, t, half_z)
    params.update({"rate_hz": rate_hz, "finger_radius": TIP_RADIUS_M, "t0_unix": float(lo)})
    try:
        return make_episode(
            t - lo,
            fp,
            fq,
            op,
            oq,
            object_id=shape_name,
            shape=mesh,
            kind="real",
            params=params,
            source=f"mit-push:{p.name}",
        )
    except PushPredictError as exc:
        raise ImportDataError(f"{p.name}: {exc}") from exc


def load_meshes(mesh_dir: str | Path) -> dict[str, Mesh]:
    """All OBJ meshes of a folder by stem (the pusher ``tip`` excluded), turned into the
    motion-capture object frame by ``MESH_YAW_OFFSET_DEG`` about ``z``."""
    d = Path(mesh_dir)
    if not d.is_dir():
        raise ImportDataError(f"{d}: mesh folder not found")
    meshes = {m.stem: load_obj(m) for m in sorted(d.glob("*.obj")) if m.stem != "tip"}
    if not meshes:
        raise ImportDataError(f"{d}: no .obj meshes")
    turn = Rotation.from_euler("z", MESH_YAW_OFFSET_DEG, degrees=True)
    out: dict[str, Mesh] = {}
    for k, m in meshes.items():
        v = turn.apply(np.asarray(m.vertices, dtype=np.float64))
        out[k] = replace(m, vertices=tuple((float(x), float(y), float(z)) for x, y, z in v))
    return out


def import_folder(
    src: str | Path, *, mesh_dir: str | Path | None = None, rate_hz: float = RECORD_HZ, progress: bool = False
) -> list[Episode]:
    """Convert every ``*.h5`` of ``src`` (sorted by name).

    ``mesh_dir`` defaults to the ``obj/`` folder two levels above ``src`` (the
    sample's layout ``<root>/abs/train`` and ``<root>/obj``).
    """
    s = Path(src)
    if not s.is_dir():
        raise ImportDataError(f"{s}: not a folder")
    files = sorted(s.glob("*.h5"))
    if not files:
        raise ImportDataError(f"{s}: no .h5 files")
    md = Path(mesh_dir) if mesh_dir is not None else s.resolve().parent.parent / "obj"
    meshes = load_meshes(md)
    if progress:
        from tqdm import tqdm

        files_iter = tqdm(files, desc="import-mit", unit="push")
    else:
        files_iter = files
    return [import_file(f, meshes, rate_hz=rate_hz) for f in files_iter]
