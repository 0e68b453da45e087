"""Marker layouts of tracked objects and a synthetic marker renderer.

Frames
------
marker
    Centre of the square black marker area; x to the right and y up as the
    marker is seen from the front, z the outward normal of the face.  The four
    corners in OpenCV ArUco order (top-left, top-right, bottom-right,
    bottom-left) are ``(-s/2, s/2, 0)``, ``(s/2, s/2, 0)``, ``(s/2, -s/2, 0)``,
    ``(-s/2, -s/2, 0)`` for side length ``s`` -- the order that
    ``cv2.SOLVEPNP_IPPE_SQUARE`` expects.
object
    The tracked body's frame; every marker has a fixed pose ``marker_in_object``.
camera
    OpenCV optical frame: x right, y down, z forward along the optical axis.

JSON layout format (see :func:`layout_from_dict`)::

    {"object_id": "box", "dictionary": "DICT_4X4_50",
     "markers": [{"id": 0, "size": 0.08,
                  "position": [0, 0, 0.075], "quaternion": [0, 0, 0, 1]}]}

``size`` is the side of the black square in metres; ``position`` and
``quaternion`` (x, y, z, w; ``quat`` is accepted too, as written by
``rig_sim.camera.Marker.to_dict``) give ``marker_in_object``.

The renderer (:func:`render_markers`) is a test fixture: it warps generated
marker images (with a white quiet zone) into a grey image by the exact
pinhole homography of each marker plane (``cv2.warpPerspective``), painting
far markers first and skipping markers seen from behind.  Lens distortion is
not rendered (the homography is only exact for a pinhole camera).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_ros.tracking.se3 import FloatArray, check_rigid, pose_matrix

#: Dictionaries accepted in layouts (names of ``cv2.aruco.DICT_*`` constants).
DICTIONARIES: tuple[str, ...] = tuple(
    sorted(
        n
        for n in dir(cv2.aruco)
        if n.startswith("DICT_") and isinstance(getattr(cv2.aruco, n), int)
    )
)


def marker_corners(size: float) -> FloatArray:
    """Corners ``(4, 3)`` of a marker of side ``size`` in its marker frame (ArUco order)."""
    h = 0.5 * float(size)
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined ArUco dictionary called ``name`` (e.g. ``"DICT_4X4_50"``)."""
    if name not in DICTIONARIES:
        raise ValidationError(f"dictionary: unknown ArUco dictionary {name!r}")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass(frozen=True, eq=False)
class MarkerSpec:
    """One square marker fixed on an object.

    Attributes
    ----------
    marker_id : int
        ArUco id in the layout's dictionary.
    size : float
        Side length of the black square, metres.
    marker_in_object : ndarray, shape (4, 4)
        Pose of the marker frame in the object frame.
    """

    marker_id: int
    size: float
    marker_in_object: FloatArray

    def corners_in_object(self) -> FloatArray:
        """The marker's corners ``(4, 3)`` in the object frame, ArUco order."""
        c = marker_corners(self.size)
        return c @ self.marker_in_object[:3, :3].T + self.marker_in_object[:3, 3]


@dataclass(frozen=True, eq=False)
class MarkerLayout:
    """All markers on one object.

    Attributes
    ----------
    object_id : str
        Name of the object (e.g. ``"box"``).
    dictionary : str
        ArUco dictionary name, one of :data:`DICTIONARIES`.
    markers : tuple of MarkerSpec
        The markers; ids are unique.
    """

    object_id: str
    dictionary: str
    markers: tuple[MarkerSpec, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.object_id, str) or not self.object_id:
            raise ValidationError("object_id: must be a non-empty string")
        dictionary = aruco_dictionary(self.dictionary)
        if not self.markers:
            raise ValidationError(f"markers: layout of {self.object_id!r} has no markers")
        n_ids = int(dictionary.bytesList.shape[0])
        seen: set[int] = set()
        for m in self.markers:
            if not 0 <= m.marker_id < n_ids:
                raise ValidationError(
                    f"markers: id {m.marker_id} outside {self.dictionary} (0..{n_ids - 1})"
                )
            if m.marker_id in seen:
                raise ValidationError(f"markers: id {m.marker_id} appears twice")
            if not (np.isfinite(m.size) and m.size > 0):
                raise ValidationError(f"markers[{m.marker_id}].size: must be > 0, got {m.size}")
            check_rigid(m.marker_in_object, f"markers[{m.marker_id}].marker_in_object")
            seen.add(m.marker_id)

    @property
    def ids(self) -> tuple[int, ...]:
        """Marker ids in layout order."""
        return tuple(m.marker_id for m in self.markers)

    def get(self, marker_id: int) -> MarkerSpec | None:
        """The marker with ``marker_id`` or ``None``."""
        for m in self.markers:
            if m.marker_id == marker_id:
                return m
        return None

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict that :func:`layout_from_dict` reads back."""
        from pushpredict_ros.tracking.se3 import to_pq

        out = []
        for m in self.markers:
            p, q = to_pq(m.marker_in_object)
            out.append(
                {
                    "id": m.marker_id,
                    "size": m.size,
                    "position": p.tolist(),
                    "quaternion": q.tolist(),
                }
            )
        return {"object_id": self.object_id, "dictionary": self.dictionary, "markers": out}


def _number_list(value: Any, n: int, field: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{field}: expected {n} numbers, got {value!r}") from exc
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValidationError(f"{field}: expected {n} finite numbers, got {value!r}")
    return arr


def layout_from_dict(data: Mapping[str, Any]) -> MarkerLayout:
    """Build a :class:`MarkerLayout` from the JSON structure described in the module doc.

    Raises :class:`ValidationError` naming the offending field.
    """
    if not isinstance(data, Mapping):
        raise ValidationError(f"layout: expected a mapping, got {type(data).__name__}")
    for key in ("object_id", "markers"):
        if key not in data:
            raise ValidationError(f"layout: missing field {key!r}")
    raw = data["markers"]
    if not isinstance(raw, Sequence) or isinstance(raw, (str, bytes)):
        raise ValidationError("markers: expected a list")
    specs = []
    for i, entry in enumerate(raw):
        if not isinstance(entry, Mapping):
            raise ValidationError(f"markers[{i}]: expected a mapping")
        for key in ("id", "size"):
            if key not in entry:
                raise ValidationError(f"markers[{i}]: missing field {key!r}")
        mid = entry["id"]
        if isinstance(mid, bool) or not isinstance(mid, int):
            raise ValidationError(f"markers[{i}].id: expected an integer, got {mid!r}")
        size = entry["size"]
        if isinstance(size, bool) or not isinstance(size, (int, float)):
            raise ValidationError(f"markers[{i}].size: expected a number, got {size!r}")
        pos = _number_list(entry.get("position", [0.0, 0.0, 0.0]), 3, f"markers[{i}].position")
        quat = _number_list(
            entry.get("quaternion", entry.get("quat", [0.0, 0.0, 0.0, 1.0])),
            4,
            f"markers[{i}].quaternion",
        )
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-6:
            raise ValidationError(
                f"markers[{i}].quaternion: not a unit quaternion (norm {norm:.6g})"
            )
        specs.append(MarkerSpec(mid, float(size), pose_matrix(pos, quat)))
    return MarkerLayout(
        str(data["object_id"]), str(data.get("dictionary", "DICT_4X4_50")), tuple(specs)
    )


def load_layout(path: str | Path) -> MarkerLayout:
    """Read a layout JSON file (see :func:`layout_from_dict`)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValidationError(f"layout file {str(p)!r}: cannot read ({exc.strerror})") from exc
    except json.JSONDecodeError as exc:
        raise ValidationError(
            f"layout file {str(p)!r}: invalid JSON ({exc.msg}, line {exc.lineno})"
        ) from exc
    return layout_from_dict(data)


#: Objects the simulated rig paints markers on (rig_sim.camera.marker_layout; meshes are not).
RIG_OBJECTS = ("polyflap", "box", "cylinder", "double_cylinder")


def rig_layout(object_id: str, shape: Any = None, world: Any = None) -> MarkerLayout:
    """The marker layout rig_sim paints on ``object_id`` (or on ``shape``), as a :class:`MarkerLayout`.

    ``object_id`` must be one of :data:`RIG_OBJECTS` unless ``shape`` is given; the shape is
    then ``world``'s (default: rig_sim's default world).
    """
    from rig_sim.camera import ARUCO_DICT, marker_layout
    from rig_sim.world import load_world

    if shape is None:
        if object_id not in RIG_OBJECTS:
            raise ValidationError(
                f"object_id: '{object_id}' has no built-in (rig_sim) marker layout; set layout_file"
            )
        w = world if world is not None else load_world()
        shape = w.object(object_id).shape
    return layout_from_dict({"object_id": object_id, "dictionary": ARUCO_DICT,
                             "markers": [m.to_dict() for m in marker_layout(shape)]})


def box_layout(
    object_id: str,
    extents: ArrayLike,
    marker_size: float,
    ids: Sequence[int],
    *,
    faces: Sequence[str] = ("+z", "+x", "-x", "+y", "-y"),
    dictionary: str = "DICT_4X4_50",
) -> MarkerLayout:
    """Markers centred on the faces of a box centred at the object origin.

    Parameters
    ----------
    extents : array, shape (3,)
        Full box side lengths along object x, y, z, metres.
    ids : sequence of int
        One marker id per entry of ``faces``.
    faces : sequence of str
        Faces named by their outward normal: ``"+x"``, ``"-x"``, ``"+y"``,
        ``"-y"``, ``"+z"``, ``"-z"``.
    """
    ext = _number_list(extents, 3, "extents")
    if len(ids) != len(faces):
        raise ValidationError(f"ids: expected {len(faces)} ids (one per face), got {len(ids)}")
    # Rotation (columns: marker x, y, z in object axes) for each face; z is the normal.
    axes = {
        "+z": ([1, 0, 0], [0, 1, 0], [0, 0, 1]),
        "-z": ([1, 0, 0], [0, -1, 0], [0, 0, -1]),
        "+x": ([0, 1, 0], [0, 0, 1], [1, 0, 0]),
        "-x": ([0, -1, 0], [0, 0, 1], [-1, 0, 0]),
        "+y": ([-1, 0, 0], [0, 0, 1], [0, 1, 0]),
        "-y": ([1, 0, 0], [0, 0, 1], [0, -1, 0]),
    }
    specs = []
    for mid, face in zip(ids, faces, strict=True):
        if face not in axes:
            raise ValidationError(f"faces: unknown face {face!r}")
        m = np.eye(4)
        m[:3, :3] = np.array(axes[face], dtype=np.float64).T
        k = "xyz".index(face[1])
        m[k, 3] = (0.5 if face[0] == "+" else -0.5) * ext[k]
        specs.append(MarkerSpec(int(mid), float(marker_size), m))
    return MarkerLayout(object_id, dictionary, tuple(specs))


# ----------------------------------------------------------------- renderer


def _padded_marker_image(
    dictionary: cv2.aruco.Dictionary, marker_id: int, cell_px: int, quiet: float
) -> NDArray[np.uint8]:
    bits = int(dictionary.markerSize) + 2
    side = bits * cell_px
    img = cv2.aruco.generateImageMarker(dictionary, marker_id, side)
    pad = round(quiet * side)
    out = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return np.asarray(out, dtype=np.uint8)


def render_markers(
    layouts: Iterable[tuple[MarkerLayout, FloatArray]],
    camera_matrix: ArrayLike,
    *,
    shape: tuple[int, int] = (480, 640),
    background: float = 110.0,
    quiet_zone: float = 0.25,
    noise_sigma: float = 0.0,
    blur_sigma: float = 0.0,
    occluders: Sequence[tuple[int, int, int, int]] = (),
    occluder_value: float = 60.0,
    cell_px: int = 24,
    rng: np.random.Generator | None = None,
) -> NDArray[np.uint8]:
    """Render the markers of posed objects into a grey image.

    Parameters
    ----------
    layouts : iterable of (MarkerLayout, ndarray (4, 4))
        Each layout with its pose ``object_in_camera`` (OpenCV camera frame).
    camera_matrix : array, shape (3, 3)
        Pinhole intrinsics ``K``; no lens distortion is rendered.
    shape : (int, int)
        Image ``(height, width)``.
    background : float
        Grey level of the background.
    quiet_zone : float
        Width of the white margin around each marker as a fraction of its side.
    noise_sigma : float
        Standard deviation of additive Gaussian noise, grey levels (needs ``rng``).
    blur_sigma : float
        Standard deviation of a Gaussian blur, pixels (0: none).
    occluders : sequence of (x0, y0, x1, y1)
        Pixel rectangles painted with ``occluder_value`` over the markers.
    cell_px : int
        Texture pixels per marker bit (texture resolution).
    rng : numpy Generator, optional
        Source of the noise.

    Returns
    -------
    ndarray, shape (H, W), uint8
    """
    k = np.asarray(camera_matrix, dtype=np.float64)
    h_img, w_img = shape
    canvas: NDArray[np.floating[Any]] = np.full((h_img, w_img), float(background), dtype=np.float32)
    items: list[tuple[float, NDArray[np.uint8], NDArray[np.float32]]] = []
    for layout, obj_in_cam in layouts:
        dictionary = aruco_dictionary(layout.dictionary)
        for m in layout.markers:
            marker_in_cam = obj_in_cam @ m.marker_in_object
            normal = marker_in_cam[:3, 2]
            centre = marker_in_cam[:3, 3]
            if centre[2] <= 1e-3 or float(normal @ centre) >= 0.0:
                continue  # behind the camera or seen from the back
            # Texture resolution about one texel per image pixel, so bilinear warping
            # neither aliases nor blurs the edges much.
            bits = int(dictionary.markerSize) + 2
            cam_px = float(k[0, 0]) * m.size / float(centre[2])
            cell = int(np.clip(np.ceil(cam_px / bits), 2, cell_px))
            tex = _padded_marker_image(dictionary, m.marker_id, cell, quiet_zone)
            half = 0.5 * m.size * tex.shape[0] / (bits * cell)
            corners_m = np.array(
                [[-half, half, 0.0], [half, half, 0.0], [half, -half, 0.0], [-half, -half, 0.0]]
            )
            pts_cam = corners_m @ marker_in_cam[:3, :3].T + centre
            if np.any(pts_cam[:, 2] <= 1e-3):
                continue
            uvw = pts_cam @ k.T
            img_pts = (uvw[:, :2] / uvw[:, 2:3]).astype(np.float32)
            items.append((float(centre[2]), tex, img_pts))
    for _, tex, img_pts in sorted(items, key=lambda t: -t[0]):
        n = tex.shape[0]
        # Texture pixel (i, j) covers [j - 0.5, j + 0.5]: its outer edges are at -0.5 and n - 0.5.
        src = np.array(
            [[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]], np.float32
        )
        hom = cv2.getPerspectiveTransform(src, img_pts)
        warped = cv2.warpPerspective(
            tex.astype(np.float32),
            hom,
            (w_img, h_img),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        mask = cv2.warpPerspective(
            np.ones_like(tex, dtype=np.float32),
            hom,
            (w_img, h_img),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        canvas = canvas * (1.0 - mask) + warped
    for x0, y0, x1, y1 in occluders:
        canvas[max(0, y0) : max(0, y1), max(0, x0) : max(0, x1)] = occluder_value
    if blur_sigma > 0:
        canvas = np.asarray(cv2.GaussianBlur(canvas, (0, 0), blur_sigma), dtype=np.float32)
    if noise_sigma > 0:
        gen = rng if rng is not None else np.random.default_rng(0)
        canvas = canvas + gen.normal(0.0, noise_sigma, canvas.shape).astype(np.float32)
    return np.clip(np.rint(canvas), 0, 255).astype(np.uint8)
