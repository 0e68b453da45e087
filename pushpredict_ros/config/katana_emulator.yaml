# Dry run of the Katana suite against the Katana emulator on loopback (no arm needed).
# Run: pushpredict launch pushpredict_ros/config/katana_emulator.yaml
# then: pushpredict call push --start 0.40 -0.08 0.03 --end 0.40 0.12 0.03 --duration 8
# Same arm driver settings as katana.yaml, but the URL points at the emulator started here.
# Faults: add e.g. "--fault, motor_timeout:2.0:3" to the emulator's args (docs/katana.md).
max_restarts: 5
sigint_timeout: 5.0
sigterm_timeout: 2.0
nodes:
  - name: katana_emulator
    module: pushpredict_ros.katana.emulator
    args: [--tcp, 127.0.0.1:15566]
    respawn: true
    respawn_delay: 0.5
  - name: arm_driver
    module: pushpredict_ros.arm_driver
    parameters:
      backend: katana
      workspace_min: [0.10, -0.35, 0.020]
      workspace_max: [0.65, 0.35, 0.40]
      max_speed: 0.05
      max_duration: 30.0
      max_joint_speed: 0.5
      still_time: 1.0
      watchdog_timeout: 1.0
      publish_object_pose: false
    env:
      PUSHPREDICT_KATANA_URL: tcp://127.0.0.1:15566
      PUSHPREDICT_KATANA_PITCH: "-1.0"
      PUSHPREDICT_KATANA_BASE_XYZ: "0.0,0.0,0.0"
      PUSHPREDICT_KATANA_BASE_YAW: "0.0"
      PUSHPREDICT_KATANA_REPLY_TIMEOUT: "0.15"
    respawn: true                          # retries until the emulator listens
    respawn_delay: 1.0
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
