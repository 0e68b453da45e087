"""World configuration of the simulated push rig, loaded from a YAML file.

The world holds what a predictor is *not* told (the reality gap): each
object's true friction, restitution, mass and off-centre centre of mass, their
per-trial variation, and the observation noise of the pose tracker.  It also
holds the physics settings, the finger, the arm base, the push protocol and the
camera.  ``rig_sim/worlds/default.yaml`` is the documented default; a file
given by the user is merged over it (only the keys it names change).

All lengths are metres, angles degrees (in the file), masses kilograms, in the
table frame ``O`` (``z = 0`` is the table surface).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import yaml

from pushpredict_core.errors import ValidationError
from pushpredict_core.features import DEFAULT_FINGER_RADIUS
from pushpredict_core.push import MOVE_S, PUSH_LENGTH_M, RECORD_HZ, STILL_S
from pushpredict_core.shapes import Box, Cylinder, DoubleCylinder, Polyflap, Shape
from rig_sim.noise import NoiseConfig as NoiseConfig  # re-exported: the noise model lives in rig_sim.noise
from rig_sim.noise import noise_from_dict

DEFAULT_WORLD_PATH = Path(__file__).with_name("worlds") / "default.yaml"
OBJECT_IDS = ("polyflap", "box", "cylinder", "double_cylinder")


@dataclass(frozen=True)
class PhysicsConfig:
    """PyBullet settings: ``time_step`` s, solver iterations, overlapping-pair determinism."""

    time_step: float = 1.0 / 240.0
    solver_iterations: int = 30
    deterministic_overlapping_pairs: int = 1
    gravity: float = 9.81
    settle_max_steps: int = 2400


@dataclass(frozen=True)
class FingerConfig:
    """The finger tip sphere and its force-limited drive (finger-only mode)."""

    radius: float = DEFAULT_FINGER_RADIUS
    mass: float = 0.05
    max_force: float = 50.0
    lateral_friction: float = 0.5
    restitution: float = 1.0


@dataclass(frozen=True)
class ObjectPhysics:
    """Physical properties of one object body.

    ``com_offset`` ``(3,)`` is the centre of mass relative to the centroid of
    the shape's solid, in the object frame (m).  Friction and restitution are
    the effective values (the table's are 1.0 so they multiply to these).
    """

    mass: float
    lateral_friction: float = 0.5
    spinning_friction: float = 0.005
    rolling_friction: float = 3e-4
    restitution: float = 0.1
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Variation:
    """Per-trial relative standard deviations (0 = none) and COM jitter std (m)."""

    friction_rel: float = 0.0
    mass_rel: float = 0.0
    com_std: float = 0.0


@dataclass(frozen=True)
class ObjectConfig:
    """One rig object: geometry, the nominal mass a predictor is told, and its true physics."""

    shape: Shape
    nominal_mass: float
    physics: ObjectPhysics
    variation: Variation = field(default_factory=Variation)
    yaw_jitter_deg: float = 30.0


@dataclass(frozen=True)
class ProtocolConfig:
    """The push protocol (paper Section IX-B, Fig. 8).

    The object's nominal position ``object_xy`` is in the table frame; pushes
    go from the arm base towards it within a cone of full angle ``cone_deg``.
    """

    length: float = PUSH_LENGTH_M
    length_spread: float = 0.05
    cone_deg: float = 20.0
    duration: float = MOVE_S + 2.0 * STILL_S
    still: float = STILL_S
    record_hz: float = RECORD_HZ
    object_xy: tuple[float, float] = (0.35, 0.0)
    object_xy_jitter: float = 0.01
    approach_min: float = 0.02
    approach_max: float = 0.06
    min_contact_height: float = 0.02
    down_clearance: float = 0.005


@dataclass(frozen=True)
class ArmConfig:
    """Katana-like arm: base position in the table frame, motor force/gain, IK rate divider."""

    base_xy: tuple[float, float] = (0.0, 0.0)
    motor_force: float = 30.0
    position_gain: float = 0.3
    ik_every: int = 4


@dataclass(frozen=True)
class CameraConfig:
    """Virtual camera: image size, frame rate, vertical field of view (deg), eye and target (table frame)."""

    width: int = 640
    height: int = 480
    fps: float = 30.0
    fov_deg: float = 45.0
    eye: tuple[float, float, float] = (0.35, -0.45, 0.38)
    target: tuple[float, float, float] = (0.35, 0.0, 0.04)
    near: float = 0.05
    far: float = 3.0


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines the simulated world (see module docstring)."""

    physics: PhysicsConfig
    finger: FingerConfig
    objects: dict[str, ObjectConfig]
    noise: NoiseConfig
    protocol: ProtocolConfig
    arm: ArmConfig
    camera: CameraConfig
    table_friction: float = 1.0
    source: str = "default"

    def object(self, object_id: str) -> ObjectConfig:
        """The configuration of object ``object_id``; unknown ids raise ValidationError."""
        if object_id not in self.objects:
            raise ValidationError(
                f"unknown object '{object_id}' (world has {sorted(self.objects)})"
            )
        return self.objects[object_id]

    def with_object(self, object_id: str, cfg: ObjectConfig) -> WorldConfig:
        objs = dict(self.objects)
        objs[object_id] = cfg
        return replace(self, objects=objs)


# ---------------------------------------------------------------- loading
def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


#: Largest world (or launch) file read, in bytes, and most YAML aliases (``*name``) it may use:
#: a "billion laughs" file (aliases of aliases) is refused before it is expanded.
MAX_YAML_BYTES = 1_000_000
MAX_YAML_ALIASES = 100
MAX_YAML_NODES = 100_000


def read_yaml_file(path: Path, what: str = "world file") -> Any:
    """Parse a small YAML text file safely (size and alias limits, text only, safe loader)."""
    try:
        size = path.stat().st_size
        if size > MAX_YAML_BYTES:
            raise ValidationError(f"{what} {path}: {size} bytes, larger than {MAX_YAML_BYTES}")
        raw = path.read_bytes()
    except OSError as exc:
        raise ValidationError(f"{what} {path}: cannot read ({exc.strerror or exc})") from exc
    if b"\0" in raw:
        raise ValidationError(f"{what} {path}: a binary file, not YAML text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValidationError(f"{what} {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    return parse_yaml(text, f"{what} {path}")


def _expanded_size(node: yaml.Node, memo: dict[int, int]) -> int:
    """Nodes of ``node`` with every alias expanded (shared nodes counted once per use)."""
    key = id(node)
    if key not in memo:
        memo[key] = 1  # a recursive alias counts once instead of looping
        if isinstance(node, yaml.SequenceNode):
            memo[key] = 1 + sum(_expanded_size(n, memo) for n in node.value)
        elif isinstance(node, yaml.MappingNode):
            memo[key] = 1 + sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    return memo[key]


def parse_yaml(text: str, what: str) -> Any:
    """``yaml.safe_load`` of ``text``, refusing alias bombs before they are expanded.

    At most :data:`MAX_YAML_ALIASES` aliases, and at most :data:`MAX_YAML_NODES` values once
    the aliases are expanded (a "billion laughs" file has few aliases but expands to 10^9).
    """
    try:
        aliases = 0
        for token in yaml.scan(text, Loader=yaml.SafeLoader):
            if isinstance(token, yaml.AliasToken):
                aliases += 1
                if aliases > MAX_YAML_ALIASES:
                    raise ValidationError(
                        f"{what}: more than {MAX_YAML_ALIASES} YAML aliases (refused: an alias bomb?)"
                    )
        if aliases:
            node = yaml.compose(text, Loader=yaml.SafeLoader)
            n = _expanded_size(node, {}) if node is not None else 0
            if n > MAX_YAML_NODES:
                raise ValidationError(
                    f"{what}: its aliases expand to {n} values, more than {MAX_YAML_NODES} "
                    "(refused: an alias bomb?)"
                )
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValidationError(f"{what}: not valid YAML ({' '.join(str(exc).split())})") from exc


def _read_yaml(path: Path) -> dict[str, Any]:
    data = read_yaml_file(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValidationError(f"world file {path}: expected a mapping at the top level")
    return data


def _fields(cls: type) -> set[str]:
    return {f.name for f in fields(cls)}


#: The keys each part of a world file may hold (anything else is a typo and is refused).
_TOP_KEYS = {"physics", "table", "finger", "noise", "protocol", "arm", "camera", "objects"}
_OBJECT_KEYS = {"shape", "nominal_mass", "physics", "variation", "yaw_jitter_deg"}
_SHAPE_KEYS = {
    "box": {"kind", "size"},
    "cylinder": {"kind", "radius", "length"},
    "double_cylinder": {"kind", "radius", "length"},
    "polyflap": {"kind", "side", "thickness", "fold_angle_deg"},
}


def _check_keys(d: dict[str, Any], allowed: set[str], where: str) -> None:
    unknown = sorted(str(k) for k in d if k not in allowed)
    if unknown:
        raise ValidationError(
            f"world: unknown key(s) {unknown} in {where} (allowed: {sorted(allowed)})"
        )


#: Upper bounds of world values (inclusive), by ``section.key``; ``objects.*`` for every object.
#: Values beyond them are not of a table-top rig and would stall or overflow the simulation.
LIMITS: dict[str, float] = {
    "physics.time_step": 0.1,
    "physics.solver_iterations": 10_000,
    "physics.deterministic_overlapping_pairs": 1,
    "physics.gravity": 100.0,
    "physics.settle_max_steps": 1_000_000,
    "finger.radius": 0.2,
    "finger.mass": 100.0,
    "finger.max_force": 10_000.0,
    "finger.lateral_friction": 10.0,
    "finger.restitution": 1.0,
    "protocol.length": 2.0,
    "protocol.length_spread": 2.0,
    "protocol.duration": 600.0,
    "protocol.still": 300.0,
    "protocol.record_hz": 1000.0,
    "protocol.object_xy_jitter": 1.0,
    "protocol.approach_min": 1.0,
    "protocol.approach_max": 1.0,
    "protocol.min_contact_height": 1.0,
    "protocol.down_clearance": 1.0,
    "arm.motor_force": 10_000.0,
    "arm.position_gain": 10.0,
    "arm.ik_every": 1000,
    "camera.width": 4096,
    "camera.height": 4096,
    "camera.fps": 1000.0,
    "camera.fov_deg": 179.0,
    "camera.near": 100.0,
    "camera.far": 1000.0,
    "table.lateral_friction": 10.0,
    "objects.*.nominal_mass": 100.0,
    "objects.*.yaw_jitter_deg": 180.0,
    "objects.*.physics.mass": 100.0,
    "objects.*.physics.lateral_friction": 10.0,
    "objects.*.physics.spinning_friction": 10.0,
    "objects.*.physics.rolling_friction": 10.0,
    "objects.*.variation.friction_rel": 1.0,
    "objects.*.variation.mass_rel": 1.0,
    "objects.*.variation.com_std": 0.1,
    "objects.*.shape.radius": 1.0,
    "objects.*.shape.length": 2.0,
    "objects.*.shape.side": 1.0,
    "objects.*.shape.thickness": 0.5,
    "objects.*.shape.fold_angle_deg": 170.0,
}
#: Largest absolute coordinate of a vector value (positions, offsets, sizes), m.
MAX_VECTOR = 10.0
MAX_OBJECTS = 100


def _limit(where: str, key: str) -> float | None:
    name = f"{where}.{key}"
    if name.startswith("objects."):
        parts = name.split(".")
        name = ".".join(["objects", "*", *parts[2:]])
    return LIMITS.get(name)


def _num(
    d: dict[str, Any],
    key: str,
    where: str,
    *,
    lo: float | None = 0.0,
    strict: bool = False,
    default: float | None = None,
) -> float:
    if key not in d:
        if default is None:
            raise ValidationError(f"world: {where}.{key} is missing")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValidationError(f"world: {where}.{key} must be a finite number, got {v!r}")
    if lo is not None and (v < lo or (strict and v == lo)):
        rel = ">" if strict else ">="
        raise ValidationError(f"world: {where}.{key} must be {rel} {lo}, got {v}")
    hi = _limit(where, key)
    if hi is not None and v > hi:
        raise ValidationError(f"world: {where}.{key} must be <= {hi:g}, got {v}")
    return float(v)


def _vec(
    d: dict[str, Any], key: str, where: str, n: int, default: tuple[float, ...]
) -> tuple[float, ...]:
    v = d.get(key, default)
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise ValidationError(f"world: {where}.{key} must be a list of {n} numbers, got {v!r}")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ValidationError(f"world: {where}.{key} must hold finite numbers, got {v!r}")
        if abs(x) > MAX_VECTOR:
            raise ValidationError(f"world: {where}.{key} values must be within +-{MAX_VECTOR:g}, got {v!r}")
        out.append(float(x))
    return tuple(out)


def _shape(object_id: str, d: dict[str, Any]) -> Shape:
    where = f"objects.{object_id}.shape"
    if not isinstance(d, dict):
        raise ValidationError(f"world: {where} must be a mapping")
    kind = d.get("kind", object_id)
    if kind in _SHAPE_KEYS:
        _check_keys(d, _SHAPE_KEYS[kind], where)
    if kind == "box":
        return Box(size=_vec(d, "size", where, 3, (0.10, 0.10, 0.15)))  # type: ignore[arg-type]
    if kind == "cylinder":
        return Cylinder(
            radius=_num(d, "radius", where, strict=True, default=0.04),
            length=_num(d, "length", where, strict=True, default=0.15),
        )
    if kind == "double_cylinder":
        return DoubleCylinder(
            radius=_num(d, "radius", where, strict=True, default=0.04),
            length=_num(d, "length", where, strict=True, default=0.15),
        )
    if kind == "polyflap":
        return Polyflap(
            side=_num(d, "side", where, strict=True, default=0.10),
            thickness=_num(d, "thickness", where, strict=True, default=0.005),
            fold_angle=math.radians(_num(d, "fold_angle_deg", where, default=90.0)),
        )
    raise ValidationError(
        f"world: {where}.kind '{kind}' unknown (box, cylinder, double_cylinder, polyflap)"
    )


def _object(object_id: str, d: dict[str, Any]) -> ObjectConfig:
    where = f"objects.{object_id}"
    if not isinstance(d, dict):
        raise ValidationError(f"world: {where} must be a mapping")
    _check_keys(d, _OBJECT_KEYS, where)
    ph = d.get("physics", {})
    if not isinstance(ph, dict):
        raise ValidationError(f"world: {where}.physics must be a mapping")
    pw = f"{where}.physics"
    _check_keys(ph, _fields(ObjectPhysics), pw)
    nominal = _num(d, "nominal_mass", where, strict=True)
    physics = ObjectPhysics(
        mass=_num(ph, "mass", pw, strict=True, default=nominal),
        lateral_friction=_num(ph, "lateral_friction", pw, default=0.5),
        spinning_friction=_num(ph, "spinning_friction", pw, default=0.005),
        rolling_friction=_num(ph, "rolling_friction", pw, default=3e-4),
        restitution=_num(ph, "restitution", pw, default=0.1),
        com_offset=_vec(ph, "com_offset", pw, 3, (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    )
    if physics.restitution > 1.0:
        raise ValidationError(f"world: {pw}.restitution must be <= 1, got {physics.restitution}")
    va = d.get("variation", {})
    if not isinstance(va, dict):
        raise ValidationError(f"world: {where}.variation must be a mapping")
    vw = f"{where}.variation"
    _check_keys(va, _fields(Variation), vw)
    variation = Variation(
        friction_rel=_num(va, "friction_rel", vw, default=0.0),
        mass_rel=_num(va, "mass_rel", vw, default=0.0),
        com_std=_num(va, "com_std", vw, default=0.0),
    )
    return ObjectConfig(
        shape=_shape(object_id, d.get("shape", {})),
        nominal_mass=nominal,
        physics=physics,
        variation=variation,
        yaw_jitter_deg=_num(d, "yaw_jitter_deg", where, default=30.0),
    )


def world_from_dict(data: dict[str, Any], source: str = "<dict>") -> WorldConfig:
    """Validate a world mapping (already merged over the default) and build a :class:`WorldConfig`."""

    _check_keys(data, _TOP_KEYS, "the world file's top level")
    sections = {
        "physics": _fields(PhysicsConfig),
        "finger": _fields(FingerConfig),
        "noise": _fields(NoiseConfig),
        "protocol": _fields(ProtocolConfig),
        "arm": _fields(ArmConfig),
        "camera": _fields(CameraConfig),
        "table": {"lateral_friction"},
    }

    def section(name: str) -> dict[str, Any]:
        s = data.get(name, {})
        if not isinstance(s, dict):
            raise ValidationError(f"world: '{name}' must be a mapping")
        if name in sections:
            _check_keys(s, sections[name], name)
        return s

    ph = section("physics")
    physics = PhysicsConfig(
        time_step=_num(ph, "time_step", "physics", strict=True, default=1.0 / 240.0),
        solver_iterations=int(_num(ph, "solver_iterations", "physics", lo=1, default=30)),
        deterministic_overlapping_pairs=int(
            _num(ph, "deterministic_overlapping_pairs", "physics", default=1)
        ),
        gravity=_num(ph, "gravity", "physics", default=9.81),
        settle_max_steps=int(_num(ph, "settle_max_steps", "physics", lo=1, default=2400)),
    )
    fi = section("finger")
    finger = FingerConfig(
        radius=_num(fi, "radius", "finger", strict=True, default=DEFAULT_FINGER_RADIUS),
        mass=_num(fi, "mass", "finger", strict=True, default=0.05),
        max_force=_num(fi, "max_force", "finger", strict=True, default=50.0),
        lateral_friction=_num(fi, "lateral_friction", "finger", default=0.5),
        restitution=_num(fi, "restitution", "finger", default=1.0),
    )
    noise = noise_from_dict(section("noise"))
    pr = section("protocol")
    dp = ProtocolConfig()  # the defaults of keys the file leaves out
    protocol = ProtocolConfig(
        length=_num(pr, "length", "protocol", strict=True, default=dp.length),
        length_spread=_num(pr, "length_spread", "protocol", default=dp.length_spread),
        cone_deg=_num(pr, "cone_deg", "protocol", default=dp.cone_deg),
        duration=_num(pr, "duration", "protocol", strict=True, default=dp.duration),
        still=_num(pr, "still", "protocol", default=dp.still),
        record_hz=_num(pr, "record_hz", "protocol", strict=True, default=dp.record_hz),
        object_xy=_vec(pr, "object_xy", "protocol", 2, dp.object_xy),  # type: ignore[arg-type]
        object_xy_jitter=_num(pr, "object_xy_jitter", "protocol", default=dp.object_xy_jitter),
        approach_min=_num(pr, "approach_min", "protocol", default=dp.approach_min),
        approach_max=_num(pr, "approach_max", "protocol", default=dp.approach_max),
        min_contact_height=_num(pr, "min_contact_height", "protocol", default=dp.min_contact_height),
        down_clearance=_num(pr, "down_clearance", "protocol", default=dp.down_clearance),
    )
    if protocol.length_spread >= protocol.length:
        raise ValidationError("world: protocol.length_spread must be smaller than protocol.length")
    if 2 * protocol.still >= protocol.duration:
        raise ValidationError(
            "world: protocol.still buffers leave no time to move within protocol.duration"
        )
    if protocol.approach_max < protocol.approach_min:
        raise ValidationError("world: protocol.approach_max must be >= protocol.approach_min")
    if protocol.cone_deg >= 180.0:
        raise ValidationError(f"world: protocol.cone_deg must be < 180, got {protocol.cone_deg}")
    ar = section("arm")
    arm = ArmConfig(
        base_xy=_vec(ar, "base_xy", "arm", 2, (0.0, 0.0)),  # type: ignore[arg-type]
        motor_force=_num(ar, "motor_force", "arm", strict=True, default=30.0),
        position_gain=_num(ar, "position_gain", "arm", strict=True, default=0.3),
        ik_every=int(_num(ar, "ik_every", "arm", lo=1, default=4)),
    )
    ca = section("camera")
    camera = CameraConfig(
        width=int(_num(ca, "width", "camera", lo=8, default=640)),
        height=int(_num(ca, "height", "camera", lo=8, default=480)),
        fps=_num(ca, "fps", "camera", strict=True, default=30.0),
        fov_deg=_num(ca, "fov_deg", "camera", strict=True, default=45.0),
        eye=_vec(ca, "eye", "camera", 3, (0.35, -0.45, 0.38)),  # type: ignore[arg-type]
        target=_vec(ca, "target", "camera", 3, (0.35, 0.0, 0.04)),  # type: ignore[arg-type]
        near=_num(ca, "near", "camera", strict=True, default=0.05),
        far=_num(ca, "far", "camera", strict=True, default=3.0),
    )
    objs = section("objects")
    if not objs:
        raise ValidationError("world: 'objects' is empty")
    if len(objs) > MAX_OBJECTS:
        raise ValidationError(f"world: {len(objs)} objects, at most {MAX_OBJECTS}")
    objects = {str(k): _object(str(k), v) for k, v in objs.items()}
    table = section("table")
    return WorldConfig(
        physics=physics,
        finger=finger,
        objects=objects,
        noise=noise,
        protocol=protocol,
        arm=arm,
        camera=camera,
        table_friction=_num(table, "lateral_friction", "table", default=1.0),
        source=source,
    )


def default_world_dict() -> dict[str, Any]:
    """The default world file as a mapping."""
    return _read_yaml(DEFAULT_WORLD_PATH)


def load_world(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> WorldConfig:
    """Load a world file merged over the default (``path=None``: the default alone).

    Raises :class:`ValidationError` naming the file or setting for an
    unreadable file, invalid YAML, or an invalid value (e.g. negative friction).
    """
    data = default_world_dict()
    source = "default"
    if path is not None:
        p = Path(path)
        data = _merge(data, _read_yaml(p))
        source = str(p)
    if overrides:
        data = _merge(data, overrides)
    return world_from_dict(data, source=source)
