"""The MCube planar-pushing set-up as a PyBullet scene: the ``physics`` baseline on the MIT pushes.

The MIT push dataset (Yu et al., IROS 2016) was recorded with a vertical steel rod (the
pusher, ``tip.obj`` of the sample: a cylinder of radius 4.7 mm and length 20 mm) moved by an
industrial arm against a flat stainless-steel object on a flat surface (ABS in the sample).
:class:`MCubeScene` builds that set-up:

- the **surface**: a static slab whose top face is the table plane ``z = 0`` (table frame
  ``O``); its lateral friction is the tuned *surface* friction;
- the **object**: the shape's convex hull (the MIT shapes are convex) with the object's mass
  (:func:`mcube_mass`) and its uniform-density inertia.  PyBullet inflates a convex hull by its
  collision margin, which in the rig's scene lifts a MIT object about 1 mm off the table and
  keeps the pusher 1 mm from its side; here the hull is shrunk by the margin
  (:data:`OBJECT_MARGIN_M`, :func:`shrunk_hull`), so the inflated hull is the mesh (up to
  rounded edges) and the object rests at its recorded height.  Its own lateral
  friction is 1, so that PyBullet's product rule makes the object-surface friction the
  surface friction and the object-pusher friction the pusher friction;
- the **pusher**: a vertical cylinder (axis ``z``) of the recorded radius and
  :data:`PUSHER_LENGTH_M`, centred at the recorded tip position (the object's mid-height
  for the imported pushes), so it covers the object's whole thickness; it does not collide
  with the surface and is driven kinematically along the recorded trajectory (a fixed
  constraint whose target moves linearly every physics step, with a force limit,
  :data:`PUSHER_MAX_FORCE_N`, far above the few newtons a push needs).

The recorded pushes are planar and start with the object at rest on the surface, so the
replay has no settling phase (:func:`replay_mcube` with ``settle=False``, the default).

Masses (:data:`MCUBE_MASS_KG`).  The sample's URDFs are not usable as they stand: every
``<mass value>`` is 0.006350, the shapes' half thickness in metres, a placeholder.  Their
``<inertia>`` tags hold the real values in the wrong fields: ``ixx`` is the mass in kg
(rect1 0.837, ellip1 0.894, ellip3 1.334, hex 0.983) and ``iyy`` the moment of inertia
about the vertical axis in kg m^2; with ``ixx`` as the mass, the uniform-density inertia
of each OBJ mesh agrees with ``iyy`` within 1 % and the density is 8130-8180 kg/m^3
(stainless steel), as checked in tests/rig_sim/test_mcube.py.  The scene therefore uses
``ixx`` as the mass, and 8150 kg/m^3 times the volume for a mesh it does not know.
With the pusher driven kinematically and quasi-static motion the mass mainly scales the
friction forces; what shapes the motion is the ratio of pusher to surface friction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from pushpredict_core.errors import ValidationError
from pushpredict_core.push import RECORD_HZ
from pushpredict_core.shapes import Mesh, Shape
from pushpredict_core.transforms import check_positions, check_quaternions
from rig_sim.objects import ObjectBody
from rig_sim.quiet import c_stdout_silenced
from rig_sim.world import ObjectPhysics, PhysicsConfig

FloatArray = NDArray[np.float64]

#: Length of the MCube pusher rod (m): the extent of the sample's ``tip.obj`` along its axis.
PUSHER_LENGTH_M = 0.020
#: Radius of the MCube pusher rod (m), as in ``tip.obj`` (the importer's ``TIP_RADIUS_M``).
PUSHER_RADIUS_M = 0.0047
PUSHER_MASS_KG = 0.05
#: Collision margin of the object's hull (m); the hull is shrunk by it (:func:`shrunk_hull`).
OBJECT_MARGIN_M = 0.001
PUSHER_MAX_FORCE_N = 200.0
#: Engine settings of the scene: the rig's, at 960 Hz.  At the rig's 240 Hz a sliding MIT object
#: sank up to 1 mm into the surface and rocked by up to 7 mrad (roll, pitch) during the faster
#: pushes; at 960 Hz both stay below 0.03 mm and 0.3 mrad (10 pushes), for 1.5x the time.
MCUBE_PHYSICS = PhysicsConfig(time_step=1.0 / 960.0)
#: Masses of the MIT objects (kg): the ``ixx`` field of the sample's URDFs (module docstring).
MCUBE_MASS_KG: dict[str, float] = {"rect1": 0.837, "ellip1": 0.894, "ellip3": 1.334, "hex": 0.983}
#: Density (kg/m^3) of a mesh not in :data:`MCUBE_MASS_KG`: that of the four MIT objects (stainless steel).
MCUBE_DENSITY = 8150.0


def mcube_mass(object_id: str, shape: Shape) -> float:
    """The object's mass (kg): :data:`MCUBE_MASS_KG` by object id (else by mesh name), else
    :data:`MCUBE_DENSITY` times the shape's volume."""
    if object_id in MCUBE_MASS_KG:
        return MCUBE_MASS_KG[object_id]
    if isinstance(shape, Mesh) and shape.name in MCUBE_MASS_KG:
        return MCUBE_MASS_KG[shape.name]
    return MCUBE_DENSITY * shape.volume


def shrunk_hull(vertices: ArrayLike, margin: float) -> FloatArray:
    """Vertices ``(K, 3)`` of the convex hull of ``vertices`` ``(V, 3)`` with every face moved
    inwards by ``margin`` (m): the hull whose inflation by ``margin`` is the original hull
    (with rounded edges and corners).  Same frame as ``vertices``."""
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    v = np.asarray(vertices, dtype=np.float64)
    hull = ConvexHull(v)
    eq = hull.equations.copy()  # (F, 4): n . x + d <= 0 inside, |n| = 1
    eq[:, 3] += margin
    inner = v[hull.vertices].mean(axis=0)
    if np.any(eq[:, :3] @ inner + eq[:, 3] >= 0):
        raise ValidationError(f"mcube: the object is thinner than twice the collision margin {margin} m")
    pts = HalfspaceIntersection(eq, inner).intersections
    return np.asarray(pts[ConvexHull(pts).vertices], dtype=np.float64)


@dataclass(frozen=True)
class MCubePhysics:
    """The MCube scene's tuned and fixed physical parameters.

    ``surface_friction``: object-surface Coulomb friction; ``pusher_friction``: object-pusher;
    ``spinning_friction``, ``rolling_friction`` (m): the object's torsional and rolling friction
    against the surface (PyBullet scales them by the surface friction); ``restitution``: of the
    object (the surface and the pusher have 1, so the product is this); ``mass`` (kg).
    """

    mass: float
    surface_friction: float = 0.2
    pusher_friction: float = 0.3
    spinning_friction: float = 0.0
    rolling_friction: float = 0.0
    restitution: float = 0.0


class MCubeScene:
    """The MCube set-up in its own PyBullet DIRECT client (module docstring).

    Parameters
    ----------
    shape : the object's geometry (object frame as in :mod:`pushpredict_core.shapes`).
    params : mass, friction and restitution (:class:`MCubePhysics`).
    pusher_radius : radius of the pusher rod (m).
    physics : time step, solver iterations, gravity (default :data:`MCUBE_PHYSICS`).
    """

    def __init__(
        self,
        shape: Shape,
        params: MCubePhysics,
        *,
        pusher_radius: float = PUSHER_RADIUS_M,
        physics: PhysicsConfig | None = None,
    ) -> None:
        if not (0.0 < pusher_radius <= 0.1):
            raise ValidationError(f"mcube: pusher_radius must be in (0, 0.1] m, got {pusher_radius!r}")
        # here, not at import: loading the physics predictor starts no engine (and prints no banner)
        with c_stdout_silenced():
            import pybullet
        from rig_sim.bullet import direct_client

        self._error: Any = pybullet.error
        ph = physics if physics is not None else MCUBE_PHYSICS
        self.dt = ph.time_step
        self.shape = shape
        self.params = params
        self.client: Any = direct_client()
        c = self.client
        c.setGravity(0.0, 0.0, -ph.gravity)
        c.setPhysicsEngineParameter(
            fixedTimeStep=ph.time_step,
            numSolverIterations=ph.solver_iterations,
            deterministicOverlappingPairs=ph.deterministic_overlapping_pairs,
            numSubSteps=0,
        )
        col = c.createCollisionShape(c.GEOM_BOX, halfExtents=[2.0, 2.0, 0.025])
        self.surface = int(c.createMultiBody(0.0, col, -1, [0.0, 0.0, -0.025]))
        c.changeDynamics(self.surface, -1, lateralFriction=params.surface_friction, restitution=1.0,
                         spinningFriction=0.0, rollingFriction=0.0)
        obj_phys = ObjectPhysics(mass=params.mass, lateral_friction=1.0, spinning_friction=params.spinning_friction,
                                 rolling_friction=params.rolling_friction, restitution=params.restitution)
        if isinstance(shape, Mesh):
            hull = shrunk_hull(shape.vertices, OBJECT_MARGIN_M)
            ocol = int(c.createCollisionShape(c.GEOM_MESH, vertices=hull.tolist()))
            if ocol < 0:
                raise ValidationError(f"mcube: PyBullet could not create the collision hull of '{shape.name}'")
            self.obj = ObjectBody(c, shape, obj_phys, collision=ocol)
            c.changeDynamics(self.obj.body, -1, collisionMargin=OBJECT_MARGIN_M)
        else:
            self.obj = ObjectBody(c, shape, obj_phys)
        pcol = c.createCollisionShape(c.GEOM_CYLINDER, radius=pusher_radius, height=PUSHER_LENGTH_M)
        park = [0.0, 0.0, 1.0]
        self.pusher = int(c.createMultiBody(PUSHER_MASS_KG, pcol, -1, park))
        c.changeDynamics(self.pusher, -1, lateralFriction=params.pusher_friction, restitution=1.0,
                         spinningFriction=0.0, rollingFriction=0.0)
        c.setCollisionFilterPair(self.pusher, self.surface, -1, -1, 0)
        self._cid = int(c.createConstraint(self.pusher, -1, -1, -1, c.JOINT_FIXED, [0, 0, 0], [0, 0, 0], park))
        c.changeConstraint(self._cid, park, maxForce=PUSHER_MAX_FORCE_N)

    def close(self) -> None:
        """Disconnect the physics client."""
        if getattr(self, "client", None) is not None:
            try:
                self.client.disconnect()
            except self._error:
                pass
            self.client = None

    def __enter__(self) -> MCubeScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_pusher(self, pos: ArrayLike) -> None:
        """Teleport the pusher (axis centre ``(3,)``, table frame) and hold it there."""
        p = [float(x) for x in np.asarray(pos, dtype=float).reshape(3)]
        self.client.resetBasePositionAndOrientation(self.pusher, p, [0, 0, 0, 1])
        self.client.resetBaseVelocity(self.pusher, [0, 0, 0], [0, 0, 0])
        self.client.changeConstraint(self._cid, p, maxForce=PUSHER_MAX_FORCE_N)

    def settle(self, max_steps: int) -> None:
        """Step until the object rests (24 steps in a row under 1 mm/s and 0.01 rad/s); raises
        :class:`ValidationError` after ``max_steps``."""
        quiet = 0
        for _ in range(max_steps):
            self.client.stepSimulation()
            lin, ang = self.obj.velocity()
            quiet = quiet + 1 if (np.linalg.norm(lin) < 1e-3 and np.linalg.norm(ang) < 1e-2) else 0
            if quiet >= 24:
                return
        raise ValidationError(f"mcube: object '{self.shape.kind}' did not settle within {max_steps} steps")

    def pusher_penetration(self) -> float:
        """Deepest current pusher-object penetration (m, >= 0)."""
        pts = self.client.getContactPoints(self.obj.body, self.pusher)
        return float(max([-cp[8] for cp in pts] + [0.0]))


def replay_mcube(
    shape: Shape,
    finger_pos: ArrayLike,
    object_pos: ArrayLike,
    object_quat: ArrayLike,
    params: MCubePhysics,
    *,
    rate_hz: float = RECORD_HZ,
    pusher_radius: float = PUSHER_RADIUS_M,
    physics: PhysicsConfig | None = None,
    settle: bool = False,
    penetration: list[float] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Replay a recorded pusher trajectory in the MCube scene.

    Parameters
    ----------
    shape : nominal object geometry.
    finger_pos : (T+1, 3) pusher axis centres, table frame, sampled at ``rate_hz``; the drive
        target moves linearly between samples, once per physics step.
    object_pos, object_quat : (3,), (4,) initial object pose ``table <- object`` (xyzw).
    params : :class:`MCubePhysics`.
    rate_hz : sample rate of ``finger_pos``; must divide the physics rate.
    pusher_radius : the rod's radius (m; the data's ``finger_radius``).
    physics : engine settings (default :data:`MCUBE_PHYSICS`).
    settle : step with the pusher held at ``finger_pos[0]`` until the object rests first
        (for non-planar starts; the MIT pushes start at rest, so the default is not to).
    penetration : if given, the deepest pusher-object penetration (m) of each recording step
        is appended to it (``T+1`` values, the first 0).

    Returns
    -------
    pos (T+1, 3), quat (T+1, 4): object poses ``table <- object`` at the pusher's stamps.
    """
    fp = check_positions(finger_pos, "replay_mcube.finger_pos")
    if fp.ndim != 2 or fp.shape[0] < 2:
        raise ValidationError(f"replay_mcube.finger_pos: expected (T+1, 3) with T >= 1, got {fp.shape}")
    p0 = check_positions(object_pos, "replay_mcube.object_pos").reshape(3)
    q0 = check_quaternions(object_quat, "replay_mcube.object_quat", tol=1e-4).reshape(4)
    ph = physics if physics is not None else MCUBE_PHYSICS
    if not (rate_hz > 0 and np.isfinite(rate_hz)):
        raise ValidationError(f"replay_mcube.rate_hz must be positive, got {rate_hz}")
    sub = 1.0 / (rate_hz * ph.time_step)
    if abs(sub - round(sub)) > 1e-6:
        raise ValidationError(
            f"replay_mcube.rate_hz {rate_hz:g} does not divide the physics rate {1 / ph.time_step:g} Hz")
    n_sub = round(sub)
    n = fp.shape[0]
    raw_p, raw_q = np.zeros((n, 3)), np.zeros((n, 4))
    with MCubeScene(shape, params, pusher_radius=pusher_radius, physics=ph) as scene:
        scene.obj.reset_pose(p0, q0 / np.linalg.norm(q0))
        scene.set_pusher(fp[0])
        c = scene.client
        if settle:
            scene.settle(ph.settle_max_steps)
        raw_p[0], raw_q[0] = scene.obj.raw_pose()
        if penetration is not None:
            penetration.append(0.0)
        change, step, cid = c.changeConstraint, c.stepSimulation, scene._cid
        contacts, body, pusher = c.getContactPoints, scene.obj.body, scene.pusher
        frac = np.arange(1, n_sub + 1) / n_sub
        for k in range(1, n):
            deepest = 0.0
            for tgt in (fp[k - 1] + np.multiply.outer(frac, fp[k] - fp[k - 1])).tolist():
                change(cid, tgt, maxForce=PUSHER_MAX_FORCE_N)
                step()
                if penetration is not None:
                    for cp in contacts(body, pusher):
                        deepest = max(deepest, -cp[8])
            if penetration is not None:
                penetration.append(deepest)
            raw_p[k], raw_q[k] = scene.obj.raw_pose()
        out_p, out_q = scene.obj.from_inertial(raw_p, raw_q)
    return out_p, out_q
