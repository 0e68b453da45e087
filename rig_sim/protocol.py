"""The paper's push protocol (Kopicki et al., Section IX-B and Fig. 8).

A push is a straight finger movement of length ``l = 25 +- 5`` cm whose
direction lies in a cone of full angle ``alpha = 20`` degrees around the
nominal direction of its kind.  Its line is chosen so that every small region
of the object's surface *as seen from the push direction* (above the lowest
contact height that keeps the tip off the table) is equally likely to be hit:
a point is drawn uniformly on the plane perpendicular to the direction over
the object's silhouette (dilated by the tip radius), and the finger-centre
ray through it is sphere-traced against the shape's signed distance; rays
that miss are redrawn.  The finger starts ``approach`` before first contact.

Push kinds and the object's orientation (all in the table frame ``O``):

- ``forward``: the finger moves horizontally from the arm base towards the
  object, and the object is turned so that the direction is its *forward
  direction* :data:`FORWARD_DIR` (object frame) +- ``yaw_jitter``.  For the
  polyflap forward is ``-x``: the finger comes over the flat plate and pushes
  the upright plate from the inside, which tips it about its hinge (paper Fig. 7,
  training pushes).
- ``backward``: the same with the object turned by 180 degrees, so the finger
  moves along ``-forward`` in the object frame (for the polyflap: it meets the
  outside of the upright plate; Fig. 7 test pushes, experiment A).
- ``down``: the finger descends from above within the cone around ``-z``
  (experiment S3) and stops ``down_clearance`` above the table.

Each trial lasts ``duration`` (10 s): the finger is still for ``still`` (1 s)
at the start and the end and moves at constant speed in between (8 s); poses
are stored at ``record_hz`` (15 Hz), 151 poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import finger_profile
from pushpredict_core.shapes import Shape
from pushpredict_core.trace import trace_contacts
from rig_sim.world import ProtocolConfig

FloatArray = NDArray[np.float64]

PUSH_KINDS = ("forward", "backward", "down")
# Finger motion direction of a forward push, in the object frame, per shape kind.
FORWARD_DIR: dict[str, tuple[float, float, float]] = {
    "box": (1.0, 0.0, 0.0),
    "cylinder": (0.0, 1.0, 0.0),  # across the axis: it rolls
    "double_cylinder": (0.0, 1.0, 0.0),
    "polyflap": (-1.0, 0.0, 0.0),  # from the flat plate's side onto the inside of the upright plate
    "mesh": (1.0, 0.0, 0.0),
}


@dataclass(frozen=True)
class Push:
    """One straight finger movement, table frame.

    Attributes
    ----------
    start, end : (3,) finger-centre positions, m.
    direction : (3,) unit direction of motion.
    contact : (3,) finger centre at the first contact with the object (at rest).
    kind : ``forward``, ``backward`` or ``down``.
    """

    start: FloatArray
    end: FloatArray
    direction: FloatArray
    contact: FloatArray
    kind: str

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    def to_params(self) -> dict[str, Any]:
        """JSON-ready description (for episode params)."""
        return {
            "push_start": [float(x) for x in self.start],
            "push_end": [float(x) for x in self.end],
            "push_direction": [float(x) for x in self.direction],
            "push_contact": [float(x) for x in self.contact],
            "push_length": self.length,
        }


def check_kind(kind: str) -> str:
    if kind not in PUSH_KINDS:
        raise ValidationError(f"push kind '{kind}' unknown (expected one of {PUSH_KINDS})")
    return kind


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


def sample_cone(axis: FloatArray, full_angle_deg: float, rng: np.random.Generator) -> FloatArray:
    """A direction ``(3,)`` uniform on the spherical cap of half angle ``full_angle/2`` around ``axis``."""
    a = _unit(np.asarray(axis, dtype=float))
    half = math.radians(full_angle_deg) / 2.0
    cos_t = rng.uniform(math.cos(half), 1.0)
    phi = rng.uniform(0.0, 2.0 * math.pi)
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    e1, e2 = _perp_basis(a)
    return _unit(cos_t * a + sin_t * (math.cos(phi) * e1 + math.sin(phi) * e2))


def _perp_basis(a: FloatArray) -> tuple[FloatArray, FloatArray]:
    helper = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = _unit(np.cross(a, helper))
    return e1, np.cross(a, e1)


def initial_yaw(
    shape: Shape,
    kind: str,
    object_xy: FloatArray,
    base_xy: FloatArray,
    jitter_deg: float,
    rng: np.random.Generator,
) -> float:
    """Object yaw (rad) that aligns its forward direction with the base-to-object direction, +- jitter."""
    u = np.asarray(object_xy, float) - np.asarray(base_xy, float)
    heading = math.atan2(u[1], u[0])
    fwd = FORWARD_DIR.get(shape.kind, (1.0, 0.0, 0.0))
    yaw = heading - math.atan2(fwd[1], fwd[0])
    if kind == "backward":
        yaw += math.pi
    yaw += math.radians(rng.uniform(-jitter_deg, jitter_deg))
    return math.atan2(math.sin(yaw), math.cos(yaw))


def sample_push(
    shape: Shape,
    obj_pos: FloatArray,
    obj_quat: FloatArray,
    kind: str,
    config: ProtocolConfig,
    radius: float,
    base_xy: FloatArray,
    rng: np.random.Generator,
    *,
    max_tries: int = 50,
) -> Push:
    """Draw a push of ``kind`` at an object resting at ``obj_pos``, ``obj_quat`` (table frame).

    Raises :class:`ValidationError` when no valid line is found in ``max_tries`` batches.
    """
    check_kind(kind)
    rot = Rotation.from_quat(obj_quat)
    pos = np.asarray(obj_pos, dtype=float)
    corners = rot.apply(shape.edges().reshape(-1, 3)) + pos  # wireframe points, table frame
    centre = 0.5 * (corners.min(axis=0) + corners.max(axis=0))
    extent = float(np.linalg.norm(corners.max(axis=0) - corners.min(axis=0)))
    if kind == "down":
        axis = np.array([0.0, 0.0, -1.0])
    else:
        u = np.zeros(3)
        u[:2] = pos[:2] - np.asarray(base_xy, dtype=float)
        axis = _unit(u)
    for _ in range(max_tries):
        d = sample_cone(axis, config.cone_deg, rng)
        e1, e2 = _perp_basis(d)
        pe1, pe2 = (corners - centre) @ e1, (corners - centre) @ e2
        lo = np.array([pe1.min(), pe2.min()]) - radius
        hi = np.array([pe1.max(), pe2.max()]) + radius
        ab = rng.uniform(lo, hi, size=(32, 2))
        origins = centre + ab[:, :1] * e1 + ab[:, 1:] * e2 - (extent + 2 * radius + 0.05) * d
        contact, hit = trace_contacts(shape, pos, obj_quat, origins, np.broadcast_to(d, origins.shape), radius,
                                      2 * extent + 4 * radius + 0.1)
        ok = hit & (contact[:, 2] >= config.min_contact_height)
        if not np.any(ok):
            continue
        c = contact[int(np.flatnonzero(ok)[0])]
        approach = rng.uniform(config.approach_min, config.approach_max)
        start = c - approach * d
        if kind == "down":
            end_z = radius + config.down_clearance
            if d[2] >= 0 or c[2] <= end_z:
                continue
            end = c + (c[2] - end_z) / (-d[2]) * d
        else:
            length = rng.uniform(
                config.length - config.length_spread, config.length + config.length_spread
            )
            end = start + length * d
            if min(start[2], end[2]) < radius + 0.002:
                continue  # would scrape the table
        return Push(start=start, end=end, direction=d, contact=c, kind=kind)
    raise ValidationError(
        f"push sampling: no valid {kind} push line found for '{shape.kind}' in {max_tries} tries"
    )


def record_times(config: ProtocolConfig) -> FloatArray:
    """Record stamps ``(T+1,)``: ``0, 1/rate, ..., duration`` (151 at 15 Hz for 10 s)."""
    n = round(config.duration * config.record_hz)
    return np.arange(n + 1, dtype=float) / config.record_hz


def finger_target(push: Push, t: float | FloatArray, config: ProtocolConfig) -> FloatArray:
    """Commanded finger centre at time(s) ``t`` (s from the trial start): ``(3,)`` or ``(N, 3)``.

    Still at ``start`` for ``still`` s, constant speed to ``end``, still again
    (:func:`pushpredict_core.push.finger_profile`).
    """
    move = config.duration - 2.0 * config.still
    return finger_profile(push.start, push.end, t, duration=move, still=config.still)
