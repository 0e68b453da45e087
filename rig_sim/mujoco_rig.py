"""The push rig in MuJoCo: a second engine for the rig's *world* (the reality a predictor learns).

:class:`MujocoRig` builds the same scene as :class:`rig_sim.scene.Rig` in
finger-only mode -- a table plane, one object with the world's true mass,
inertia, centre-of-mass offset and friction, and the finger tip sphere -- as
an MJCF string, and runs the same push protocol, returning the same
:class:`rig_sim.scene.Recording`.  Each rig owns its own ``MjModel`` /
``MjData`` (no module-level engine state).  PyBullet stays the engine of the
fake Katana and of the ``physics`` predictor; MuJoCo only generates data.

Contact model (see docs/rig.md, "The MuJoCo world"):

- MuJoCo's soft contacts (``solref`` time constant and damping ratio,
  ``solimp`` impedance) with an *elliptic* friction cone (exact Coulomb
  isotropy; a pyramidal cone makes sliding friction depend on direction) and
  ``impratio`` 10 (stiff friction in the elliptic cone: less creep of a box
  that should stick), Newton solver, ``implicitfast`` integrator, 480 Hz with
  a contact time constant of 5 ms (at 240 Hz the shortest allowed, 10 ms, let
  a finger wedged in the double cylinder's groove sink up to 9 mm into it;
  at 480 Hz and 5 ms the deepest in 60 random pushes per object is about
  2 mm), and 2 no-slip iterations (without them MuJoCo's soft friction lets
  a resting cylinder creep by centimetres in 10 s).
- Contacts are explicit ``<pair>`` elements (every geom has ``contype = 0``),
  so each pair gets the friction PyBullet would use: object-table
  ``lateral_friction x table.lateral_friction`` (PyBullet multiplies the two
  bodies' values; MuJoCo would take the maximum), finger-object
  ``lateral_friction x finger.lateral_friction``; torsional (= the world's
  ``spinning_friction``) and rolling (= ``rolling_friction``) with
  ``condim = 6``.  The finger does not collide with the table (push lines keep
  it above the table, as in the PyBullet rig).
- Restitution is not modelled: MuJoCo's contacts are soft and critically
  damped (damping ratio 1), so the world's ``restitution`` keys are accepted
  and ignored (the pushes are quasi-static; PyBullet's values are <= 0.1).
- The finger (``finger_drive="actuated"``, default) is a sphere of
  ``finger.mass`` on three slide joints (x, y, z; gravity compensated),
  each driven by a position servo (``finger_kp``, critically damped) whose
  force is limited to ``finger.max_force`` per axis: like the PyBullet rig's
  force-limited constraint, a push that jams the object against the table
  stalls the finger instead of driving it through the object.
  ``finger_drive="mocap"`` moves a mocap body kinematically (no force limit:
  a jammed push then sinks the finger up to centimetres into the object).

Frames: the table frame ``O`` (``z = 0`` the table surface); the object's
body frame *is* its object frame ``B`` (the inertial frame is given
separately), so poses need no conversion.  MuJoCo quaternions are
``wxyz``; everything this module returns is ``xyzw`` like the PyBullet rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from pushpredict_core.errors import ValidationError
from pushpredict_core.shapes import BoxPart, Mesh, Shape
from rig_sim.objects import mass_properties
from rig_sim.protocol import Push, finger_target, record_times
from rig_sim.world import ObjectPhysics, WorldConfig, load_world

FloatArray = NDArray[np.float64]
ENGINES = ("pybullet", "mujoco")
PARK = np.array([0.0, 0.0, 0.6])  # finger park position, far above the table
_CYL_Z_TO_X = Rotation.from_rotvec([0.0, math.pi / 2, 0.0])  # MuJoCo cylinder axis z -> part axis x


@dataclass(frozen=True)
class MujocoConfig:
    """MuJoCo settings of the world engine (chosen deliberately; docs/rig.md).

    ``time_step`` s (480 Hz, a multiple of the 15 Hz record rate);
    ``cone`` ``elliptic`` or ``pyramidal``; ``impratio`` friction-to-normal
    impedance ratio; ``solref`` (time constant s, damping ratio) and
    ``solimp`` (d0, dwidth, width m, midpoint, power) of every contact;
    ``iterations`` / ``tolerance`` of the Newton solver; ``finger_drive``
    ``actuated`` (force-limited position servos, gain ``finger_kp`` N/m) or
    ``mocap`` (kinematic); ``settle_damping``
    (1/s) damps the object while it settles before a push, for at most
    ``settle_max_s`` simulated seconds (as PyBullet's rig: 7200 steps at 240 Hz).
    ``noslip_iterations`` of MuJoCo's no-slip post-solver remove the creep of
    its soft friction constraints: without them a resting cylinder rolls on
    at 0.3-0.7 mm/s for tens of seconds (its rolling friction never holds).
    """

    time_step: float = 1.0 / 480.0
    cone: str = "elliptic"
    impratio: float = 10.0
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    iterations: int = 100
    tolerance: float = 1e-10
    noslip_iterations: int = 2
    integrator: str = "implicitfast"
    finger_drive: str = "actuated"
    finger_kp: float = 2000.0
    settle_damping: float = 0.5
    settle_max_s: float = 30.0

    def __post_init__(self) -> None:
        if not (self.time_step > 0 and math.isfinite(self.time_step)):
            raise ValidationError(f"mujoco: time_step must be positive, got {self.time_step}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValidationError(f"mujoco: cone '{self.cone}' unknown (elliptic, pyramidal)")
        if self.finger_drive not in ("actuated", "mocap"):
            raise ValidationError(f"mujoco: finger_drive '{self.finger_drive}' unknown (actuated, mocap)")
        if not (self.finger_kp > 0 and math.isfinite(self.finger_kp)):
            raise ValidationError(f"mujoco: finger_kp must be positive, got {self.finger_kp}")
        if self.solref[0] < 2.0 * self.time_step:
            raise ValidationError(f"mujoco: solref time constant {self.solref[0]} must be >= 2 x time_step")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MujocoConfig:
        """Settings from a mapping; unknown keys raise :class:`ValidationError`."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValidationError(f"mujoco: unknown setting(s) {unknown} (known: {sorted(names)})")
        return cls(**d)


def check_engine(engine: str) -> str:
    """``engine`` if it is a world engine (``pybullet``, ``mujoco``), else :class:`ValidationError`."""
    if engine not in ENGINES:
        raise ValidationError(f"engine '{engine}' unknown (expected one of {', '.join(ENGINES)})")
    return engine


def _f(x: ArrayLike) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(x, dtype=float)))


def _wxyz(quat_xyzw: ArrayLike) -> FloatArray:
    q = np.asarray(quat_xyzw, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])


def _object_geoms(shape: Shape) -> tuple[list[str], list[str]]:
    """MJCF ``<geom>`` elements of the object (object frame) and ``<asset>`` elements (meshes)."""
    if isinstance(shape, Mesh):
        v = np.asarray(shape.vertices, dtype=float)
        f = np.asarray(shape.faces, dtype=int)
        asset = f'<mesh name="objmesh" vertex="{_f(v.ravel())}" face="{" ".join(str(i) for i in f.ravel())}"/>'
        return ['<geom name="obj0" type="mesh" mesh="objmesh"/>'], [asset]
    geoms = []
    for i, part in enumerate(shape.parts()):
        if isinstance(part, BoxPart):
            q, size = part.rot.as_quat(), _f(part.half)
            kind = "box"
        else:
            q = (part.rot * _CYL_Z_TO_X).as_quat()
            size = _f([part.radius, part.half_length])
            kind = "cylinder"
        geoms.append(f'<geom name="obj{i}" type="{kind}" size="{size}" pos="{_f(part.centre)}" quat="{_f(_wxyz(q))}"/>')
    return geoms, []


def scene_xml(shape: Shape, physics: ObjectPhysics, world: WorldConfig, config: MujocoConfig) -> str:
    """The MJCF of a rig scene: table plane, object (free joint, true inertia), the finger."""
    mp = mass_properties(shape, physics.mass, physics.com_offset)
    geoms, assets = _object_geoms(shape)
    fin = world.finger
    obj_mu = physics.lateral_friction
    fr_table = f"{_f(obj_mu * world.table_friction)} {_f(obj_mu * world.table_friction)}"
    fr_finger = f"{_f(obj_mu * fin.lateral_friction)} {_f(obj_mu * fin.lateral_friction)}"
    spin_roll = f"{_f(physics.spinning_friction)} {_f(physics.rolling_friction)} {_f(physics.rolling_friction)}"
    common = f'solref="{_f(config.solref)}" solimp="{_f(config.solimp)}" condim="6" margin="0"'
    pairs = []
    sphere = f'<geom name="finger" type="sphere" size="{_f(fin.radius)}" mass="{_f(fin.mass)}"/>'
    if config.finger_drive == "mocap":
        finger = f'<body name="finger" mocap="true" pos="{_f(PARK)}">{sphere}</body>'
        actuators = ""
    else:
        joints = "".join(
            f'<joint name="f{a}" type="slide" axis="{ax}"/>'
            for a, ax in zip("xyz", ("1 0 0", "0 1 0", "0 0 1"), strict=True)
        )
        i_sphere = 0.4 * fin.mass * fin.radius**2  # solid sphere
        inertial = f'<inertial pos="0 0 0" mass="{_f(fin.mass)}" diaginertia="{_f(3 * [i_sphere])}"/>'
        finger = f'<body name="finger" pos="0 0 0" gravcomp="1">{inertial}{joints}{sphere}</body>'
        kv = 2.0 * math.sqrt(config.finger_kp * fin.mass)  # critical damping
        fr = f"{_f(-fin.max_force)} {_f(fin.max_force)}"
        actuators = (
            "<actuator>"
            + "".join(
                f'<position joint="f{a}" kp="{_f(config.finger_kp)}" kv="{_f(kv)}" '
                f'forcelimited="true" forcerange="{fr}"/>'
                for a in "xyz"
            )
            + "</actuator>"
        )
    for i in range(len(geoms)):
        pairs.append(f'<pair geom1="table" geom2="obj{i}" friction="{fr_table} {spin_roll}" {common}/>')
        pairs.append(f'<pair geom1="finger" geom2="obj{i}" friction="{fr_finger} {spin_roll}" {common}/>')
    return f"""<mujoco model="pushpredict-rig">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{_f(config.time_step)}" gravity="0 0 {_f(-world.physics.gravity)}"
          cone="{config.cone}" impratio="{_f(config.impratio)}" solver="Newton"
          iterations="{config.iterations}" tolerance="{_f(config.tolerance)}"
          integrator="{config.integrator}" noslip_iterations="{config.noslip_iterations}"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset>{"".join(assets)}</asset>
  <worldbody>
    <geom name="table" type="plane" size="1 1 0.1"/>
    <body name="object" pos="0 0 1">
      <freejoint name="object"/>
      <inertial pos="{_f(mp.com)}" quat="{_f(_wxyz(mp.principal_quat))}" mass="{_f(mp.mass)}"
                diaginertia="{_f(mp.principal_moments)}"/>
      {"".join(geoms)}
    </body>
    {finger}
  </worldbody>
  <contact>{"".join(pairs)}</contact>
  {actuators}
</mujoco>
"""


class MujocoRig:
    """A MuJoCo push rig with one object, finger-only mode (see the module docstring).

    Same interface as :class:`rig_sim.scene.Rig` for what the dataset uses:
    :meth:`place_object`, :meth:`settle`, :meth:`object_pose`, :meth:`run_push`.

    Parameters
    ----------
    shape : the object's geometry (object frame as in :mod:`pushpredict_core.shapes`).
    physics : the object's true physical properties.
    world : world configuration (default: ``rig_sim/worlds/default.yaml``).
    config : MuJoCo settings (default :class:`MujocoConfig`).
    """

    mode = "finger"
    arm = None

    def __init__(
        self,
        shape: Shape,
        physics: ObjectPhysics,
        *,
        world: WorldConfig | None = None,
        config: MujocoConfig | None = None,
    ) -> None:
        import mujoco

        self._mj = mujoco
        self.world = world if world is not None else load_world()
        self.config = config if config is not None else MujocoConfig()
        self.shape = shape
        self.physics = physics
        self.xml = scene_xml(shape, physics, self.world, self.config)
        try:
            self.model: Any = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as exc:
            raise ValidationError(f"MuJoCo could not build the scene of '{shape.kind}': {exc}") from exc
        self.data: Any = mujoco.MjData(self.model)
        self.dt = float(self.model.opt.timestep)
        m = self.model
        self._obj_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._finger_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "finger")
        jnt = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object")
        self._qadr = int(m.jnt_qposadr[jnt])
        self._vadr = int(m.jnt_dofadr[jnt])
        d = self.data
        if self.config.finger_drive == "mocap":
            self._finger_now = d.mocap_pos[0]  # (3,) views into MjData
            self._finger_cmd = d.mocap_pos[0]
            self._fq: slice | None = None
        else:
            fx = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "fx")
            a, v = int(m.jnt_qposadr[fx]), int(m.jnt_dofadr[fx])
            self._finger_now = d.qpos[a : a + 3]
            self._finger_cmd = d.ctrl[0:3]
            self._fq = slice(v, v + 3)
        self._step_count = 0
        self.set_finger(PARK)
        mujoco.mj_forward(m, d)

    # ------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Release the model and data (nothing else is held)."""
        self.data = None
        self.model = None

    def __enter__(self) -> MujocoRig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ finger
    def finger_pose(self) -> tuple[FloatArray, FloatArray]:
        """Tip-sphere centre ``(3,)`` and orientation ``(4,)`` xyzw, table frame."""
        return np.array(self._finger_now, dtype=float), np.array([0.0, 0.0, 0.0, 1.0])

    def set_finger(self, pos: ArrayLike) -> None:
        """Teleport the finger (tip centre ``(3,)``) at rest and hold it there."""
        p = np.asarray(pos, dtype=float)
        self._finger_now[:] = p
        self._finger_cmd[:] = p
        if self._fq is not None:
            self.data.qvel[self._fq] = 0.0
        self._mj.mj_forward(self.model, self.data)

    def command_finger(self, pos: ArrayLike) -> None:
        """Command the finger towards tip centre ``pos`` ``(3,)`` for the coming step(s)."""
        self._finger_cmd[:] = np.asarray(pos, dtype=float)

    # ------------------------------------------------------------ object
    def object_pose(self) -> tuple[FloatArray, FloatArray]:
        """Object pose ``table <- object``: ``(3,)``, ``(4,)`` xyzw."""
        q = self.data.qpos[self._qadr : self._qadr + 7]
        return np.array(q[:3], dtype=float), np.array([q[4], q[5], q[6], q[3]], dtype=float)

    def velocity(self) -> tuple[FloatArray, FloatArray]:
        """Linear ``(3,)`` velocity of the object-frame origin (table frame) and angular ``(3,)`` (object frame)."""
        v = self.data.qvel[self._vadr : self._vadr + 6]
        return np.array(v[:3], dtype=float), np.array(v[3:], dtype=float)

    def place_object(self, pos: ArrayLike, quat: ArrayLike) -> None:
        """Teleport the object (object-frame pose ``table <- object``, quaternion xyzw) with zero velocity."""
        a = self._qadr
        self.data.qpos[a : a + 3] = np.asarray(pos, dtype=float)
        self.data.qpos[a + 3 : a + 7] = _wxyz(quat)
        self.data.qvel[self._vadr : self._vadr + 6] = 0.0
        self._mj.mj_forward(self.model, self.data)

    def settle(
        self,
        *,
        max_steps: int | None = None,
        lin_tol: float = 1e-3,
        ang_tol: float = 1e-2,
        quiet_steps: int = 48,
    ) -> int:
        """Step until the object rests (``quiet_steps`` in a row below the tolerances); returns steps.

        The object's joint is damped while settling (a cylinder with an off-axis
        centre of mass rocks for long otherwise), then undamped for the push.
        Raises :class:`rig_sim.scene.SettleError` after ``max_steps`` (default
        ``settle_max_s`` of simulated time).
        """
        from rig_sim.scene import SettleError

        if max_steps is None:
            max_steps = round(self.config.settle_max_s / self.dt)
        # damping rate c (1/s) on the linear and angular velocity: mass x c and moments x c
        c = self.config.settle_damping
        damping = self.model.dof_damping
        sl = slice(self._vadr, self._vadr + 6)
        moments = mass_properties(self.shape, self.physics.mass, self.physics.com_offset).principal_moments
        damping[sl] = (*(3 * [c * self.physics.mass]), *(c * moments))
        quiet = 0
        try:
            for k in range(1, max_steps + 1):
                self.step()
                lin, ang = self.velocity()
                if np.linalg.norm(lin) < lin_tol and np.linalg.norm(ang) < ang_tol:
                    quiet += 1
                    if quiet >= quiet_steps:
                        return k
                else:
                    quiet = 0
        finally:
            damping[sl] = 0.0
        raise SettleError(f"object '{self.shape.kind}' did not settle within {max_steps} steps")

    def step(self) -> None:
        self._mj.mj_step(self.model, self.data)
        self._step_count += 1

    def penetration(self) -> float:
        """Deepest current finger-object penetration (m, >= 0)."""
        d = self.data
        deepest = 0.0
        fg = self._finger_geom
        for i in range(int(d.ncon)):
            c = d.contact[i]
            if (c.geom1 == fg or c.geom2 == fg) and -c.dist > deepest:
                deepest = float(-c.dist)
        return deepest

    # ------------------------------------------------------------ trial
    def run_push(self, push: Push, *, camera: Any = None, image_hz: float | None = None) -> Any:
        """Execute one trial of the protocol (finger at ``push.start`` first) and record it.

        Returns a :class:`rig_sim.scene.Recording` (``joints`` ``(T+1, 0)``, no
        images).  The finger-object penetration is the deepest over every
        physics step of each record interval, as in the PyBullet rig.
        """
        from rig_sim.scene import Recording

        if camera is not None:
            raise ValidationError("the MuJoCo world renders no camera frames (use --engine pybullet)")
        cfg = self.world.protocol
        stamps = record_times(cfg)
        n_phys = round(cfg.duration / self.dt)
        every = n_phys / (stamps.shape[0] - 1)
        if abs(every - round(every)) > 1e-9:
            raise ValidationError(
                f"mujoco: physics rate {1 / self.dt:g} Hz is not a multiple of protocol.record_hz {cfg.record_hz:g}"
            )
        rec_every = round(every)
        self.set_finger(push.start)
        self._step_count = 0
        n = stamps.shape[0]
        fp, fq = np.zeros((n, 3)), np.zeros((n, 4))
        op, oq = np.zeros((n, 3)), np.zeros((n, 4))
        cmd, pen = np.zeros((n, 3)), np.zeros(n)

        def record(k: int) -> None:
            fp[k], fq[k] = self.finger_pose()
            op[k], oq[k] = self.object_pose()

        record(0)
        cmd[0] = push.start
        targets = finger_target(push, self.dt * np.arange(1, n_phys + 1, dtype=np.float64), cfg)
        m, d = self.model, self.data
        step = self._mj.mj_step
        cmd_view = self._finger_cmd
        fg = self._finger_geom
        deepest = 0.0
        for i in range(1, n_phys + 1):
            cmd_view[:] = targets[i - 1]
            step(m, d)
            # contacts: only the finger pairs, read through the array view (no per-contact objects)
            if d.ncon:
                con = d.contact
                hit = (con.geom1 == fg) | (con.geom2 == fg)
                if hit.any():
                    deepest = max(deepest, float(-con.dist[hit].min()))
            if i % rec_every == 0:
                k = i // rec_every
                record(k)
                cmd[k] = targets[i - 1]
                pen[k] = deepest
                deepest = 0.0
        self._step_count += n_phys
        return Recording(
            stamps=stamps,
            finger_pos=fp,
            finger_quat=fq,
            object_pos=op,
            object_quat=oq,
            commanded=cmd,
            penetration=pen,
            joints=np.zeros((n, 0)),
            images=[],
        )
