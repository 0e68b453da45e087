"""Data shared by the command-line tool and the ROS nodes: dataset bags (rosbag2), output-path
safety, and the registration of predictors that live outside the core (``physics``).

Layering: pushpredict_core <- rig_sim <- pushpredict_data <- pushpredict_ros, pushpredict (CLI).
"""
