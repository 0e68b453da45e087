# The pushpredict node suite on the REAL Katana arm (backend katana, see docs/katana.md).
# Run: pushpredict launch pushpredict_ros/config/katana.yaml   (add --dry-run to see commands)
# Dry-run first against the emulator: pushpredict_ros/config/katana_emulator.yaml.
# The arm must be calibrated with KNI first; the arm driver refuses an uncalibrated arm.
# ROS_DOMAIN_ID: set `domain_id: N` here, or export ROS_DOMAIN_ID, else a per-run value is used.
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is always set by the launcher.
max_restarts: 5
sigint_timeout: 5.0
sigterm_timeout: 2.0
nodes:
  - name: arm_driver
    module: pushpredict_ros.arm_driver
    parameters:
      backend: katana
      # Driver limits, table frame (z = 0 on the table, m), checked before anything moves:
      workspace_min: [0.10, -0.35, 0.020]  # lower corner of the finger-sphere-centre box
      workspace_max: [0.65, 0.35, 0.40]    # upper corner
      max_speed: 0.05                      # m/s along a push (paper: 25 cm in 10 s)
      max_duration: 30.0                   # s, longest push
      max_joint_speed: 0.5                 # rad/s, caps the Katana joint velocity limits
      still_time: 1.0                      # s at rest before and after the line
      watchdog_timeout: 1.0                # s without a position reading -> stop the arm
      publish_object_pose: false           # the real rig has no ground-truth object pose
    env:
      # Katana settings (read by pushpredict_ros/backends/katana.py):
      PUSHPREDICT_KATANA_URL: tcp://192.168.1.1:5566   # Katana 300 serial: /dev/ttyUSB0
      PUSHPREDICT_KATANA_PITCH: "-1.0"                 # finger elevation along a push, rad
      PUSHPREDICT_KATANA_BASE_XYZ: "0.0,0.0,0.0"       # katana_base_link in the table frame, m
      PUSHPREDICT_KATANA_BASE_YAW: "0.0"               # rad about the table's z
      PUSHPREDICT_KATANA_REPLY_TIMEOUT: "0.15"         # s per request (3 retries)
    respawn: false                         # a fault on the real arm needs an operator
  - name: recorder
    module: pushpredict_ros.recorder
    respawn: true
    respawn_delay: 1.0
  - name: trainer
    module: pushpredict_ros.trainer
    respawn: true
    respawn_delay: 1.0
  - name: predictor
    module: pushpredict_ros.predictor
    respawn: true
    respawn_delay: 1.0
  - name: planner                        # PushToGoal: pushes planned with the newest model
    module: pushpredict_ros.planner
    respawn: true
    respawn_delay: 1.0
