# Default world of the simulated push rig (rig_sim).  Units: metres, kilograms,
# seconds, degrees.  Frame: the table frame O, z = 0 on the table surface, the
# arm base at arm.base_xy.  A user world file is merged over this one: name
# only the keys you change.  Documented in docs/rig.md.

physics:
  time_step: 0.004166666666666667   # 1/240 s
  solver_iterations: 30
  deterministic_overlapping_pairs: 1  # 0 and 1 both deterministic but differ
  gravity: 9.81
  settle_max_steps: 7200              # resting the object before a push; raises if exceeded

table:
  lateral_friction: 1.0               # PyBullet multiplies frictions: 1.0 makes the object's own value effective

finger:
  radius: 0.015                       # tip sphere radius
  mass: 0.05
  max_force: 50.0                     # N, force limit of the finger-only drive constraint
  lateral_friction: 0.5               # finger-object friction = this x object lateral_friction
  restitution: 1.0                    # multiplied with the object's restitution

# Observation noise of the pose tracker on the recorded object poses (rig_sim/noise.py,
# docs/rig.md).  Bags keep the exact poses too (/pushpredict/object_pose_exact);
# `pushpredict simulate --ground-truth` records the exact poses as the observed ones.
# model tracker: per axis, a drifting bias (first-order Gauss-Markov, time constant
# bias_time_constant) plus white noise, fitted to the marker tracker on rig-rendered box
# pushes (docs/tracker.md: median 0.38 mm / 0.15 deg; about 60 % of the variance in the
# bias, measured lag-1 autocorrelation 0.68 / 0.62 at 15 Hz).
# model independent: the earlier default, independent per frame; its keys are
#   position_std: 0.002  (per axis, m)   rotation_std_deg: 1.0  (per axis, deg)
# model none: no noise.
noise:
  model: tracker
  position_white_std: 0.00016         # per axis, m
  position_bias_std: 0.00019          # per axis, m (stationary std of the bias)
  rotation_white_std_deg: 0.06        # per axis of a rotation vector, deg
  rotation_bias_std_deg: 0.08
  bias_time_constant: 1.5             # s

# The push protocol of the paper (Section IX-B, Fig. 8).
protocol:
  length: 0.25                        # push length l = 25 +- 5 cm (uniform)
  length_spread: 0.05
  cone_deg: 20.0                      # full cone angle alpha around the nominal direction
  duration: 10.0                      # s per trial ...
  still: 1.0                          # ... with the finger still for 1 s at the start and the end
  record_hz: 15.0                     # poses stored at 15 Hz: 150 steps, 151 poses
  object_xy: [0.35, 0.0]              # nominal object position; pushes go from the arm base towards it
  object_xy_jitter: 0.01              # uniform +- jitter of the object position per axis
  approach_min: 0.02                  # finger travel before first contact, uniform in [min, max]
  approach_max: 0.06
  min_contact_height: 0.02            # lowest finger-centre height at contact (keeps the tip off the table)
  down_clearance: 0.005               # down pushes end this far above the table (tip surface)

arm:
  base_xy: [0.0, 0.0]
  motor_force: 30.0
  position_gain: 0.3
  ik_every: 4                         # IK at 240/4 = 60 Hz

camera:
  width: 640
  height: 480
  fps: 30.0
  fov_deg: 45.0                       # vertical field of view
  eye: [0.35, -0.45, 0.38]
  target: [0.35, 0.0, 0.04]
  near: 0.05
  far: 3.0

# Objects.  `nominal_mass` and the shape are what a predictor (e.g. the
# physics-engine baseline) is told; `physics` is the hidden truth of this world;
# `variation` draws per-trial changes (relative std of friction and mass, COM
# jitter std in m); `yaw_jitter_deg` is the uniform +- spread of the object's
# yaw about the orientation the push kind defines.
objects:
  polyflap:
    shape: {kind: polyflap, side: 0.10, thickness: 0.005, fold_angle_deg: 90.0}
    nominal_mass: 0.10
    physics:
      mass: 0.105
      lateral_friction: 0.45
      spinning_friction: 0.004
      rolling_friction: 0.0003
      restitution: 0.05
      com_offset: [0.002, 0.003, 0.0]
    variation: {friction_rel: 0.03, mass_rel: 0.01, com_std: 0.0005}
    yaw_jitter_deg: 30.0
  box:
    shape: {kind: box, size: [0.10, 0.10, 0.15]}
    nominal_mass: 0.30
    physics:
      mass: 0.31
      lateral_friction: 0.5
      spinning_friction: 0.006
      rolling_friction: 0.0003
      restitution: 0.1
      com_offset: [0.003, -0.002, -0.005]
    variation: {friction_rel: 0.03, mass_rel: 0.01, com_std: 0.0005}
    yaw_jitter_deg: 45.0
  cylinder:
    shape: {kind: cylinder, radius: 0.04, length: 0.15}
    nominal_mass: 0.30
    physics:
      mass: 0.29
      lateral_friction: 0.55
      spinning_friction: 0.003
      rolling_friction: 0.0003          # removes PyBullet's rolling energy gain at 240 Hz
      restitution: 0.1
      com_offset: [0.004, 0.0, 0.0]
    variation: {friction_rel: 0.03, mass_rel: 0.01, com_std: 0.0005}
    yaw_jitter_deg: 20.0
  double_cylinder:
    shape: {kind: double_cylinder, radius: 0.04, length: 0.15}
    nominal_mass: 0.50
    physics:
      mass: 0.52
      lateral_friction: 0.5
      spinning_friction: 0.005
      rolling_friction: 0.0003
      restitution: 0.1
      com_offset: [0.0, 0.003, 0.0]
    variation: {friction_rel: 0.03, mass_rel: 0.01, com_std: 0.0005}
    yaw_jitter_deg: 30.0
