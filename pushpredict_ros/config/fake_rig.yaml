# The pushpredict node suite on the fake (simulated) arm.
# Run: pushpredict launch pushpredict_ros/config/fake_rig.yaml   (add --dry-run to see commands)
# ROS_DOMAIN_ID: set `domain_id: N` here, or export ROS_DOMAIN_ID, else a per-run value is used.
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is always set by the launcher.
max_restarts: 5
sigint_timeout: 5.0
sigterm_timeout: 2.0
nodes:
  - name: arm_driver
    module: pushpredict_ros.arm_driver
    parameters:
      backend: fake
    respawn: true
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
