# The node suite on the fake (simulated) rig with the object pose coming from the camera:
# arm_driver renders camera frames -> pose_tracker -> /pushpredict/object_pose -> recorder.
# The simulator's true object pose goes to /pushpredict/object_pose_truth; the recorder keeps it
# as the episodes' exact poses (/pushpredict/object_pose_exact in the bags), never as observations.
# Run: pushpredict launch pushpredict_ros/config/fake_rig_tracked.yaml   (add --dry-run to see commands)
# ROS_DOMAIN_ID: set `domain_id: N` here, or export ROS_DOMAIN_ID, else a per-run value is used.
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is always set by the launcher.
# Test: tests/pushpredict_ros/test_tracker_pipeline.py
max_restarts: 5
sigint_timeout: 5.0
sigterm_timeout: 2.0
nodes:
  - name: arm_driver
    module: pushpredict_ros.arm_driver
    parameters:
      backend: fake
      object_id: box
      # The default world with a 320x240 camera: 640x480 rgb8 frames (921 kB) sent best
      # effort over Fast DDS lost the first and last frame of a push, so the recorder's
      # object stream did not cover the push. Path relative to the repository root.
      world: pushpredict_ros/config/world_camera_320x240.yaml
      # speed 0 (as fast as possible): rendering (~20 ms a frame) paces the simulation and
      # the tracker (a few ms a frame) keeps up.
      speed: 0.0
      camera_rate: 15.0
      publish_object_pose: true
      object_pose_topic: /pushpredict/object_pose_truth
    respawn: true
    respawn_delay: 1.0
  - name: pose_tracker
    module: pushpredict_ros.tracker_node
    parameters:
      object_id: box
      image_topic: /camera/image_raw
      camera_info_topic: /camera/camera_info
      pose_topic: /pushpredict/object_pose
      # rig_sim.camera.Camera(load_world().camera).pose() of the default world:
      # x y z (m), qx qy qz qw, OpenCV optical frame in the table frame.
      camera_in_table: [0.349999985, -0.449999975, 0.379999975, 0.895218716, 0.0, 0.0, -0.445627031]
    respawn: true
    respawn_delay: 1.0
  - name: recorder
    module: pushpredict_ros.recorder
    parameters:
      object_pose_topic: /pushpredict/object_pose
      object_pose_exact_topic: /pushpredict/object_pose_truth
      source: ros_tracker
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
