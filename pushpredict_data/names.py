"""Topic, service, action and frame names: the one definition the bags, the nodes and the
command-line tool share.

Names are absolute (``/pushpredict/...``) so that nodes started in separate processes meet
without remapping; each node also takes its topic names as parameters.  A recorded bag
(docs/bags.md) carries the pose and camera topics under the same names as the live system,
so a bag replays onto a running suite unchanged.
"""

from __future__ import annotations

__all__ = [
    "CAMERA_IMAGE",
    "CAMERA_INFO",
    "CANDIDATE_MARKERS",
    "EPISODES",
    "EPISODE_MARKER",
    "EXECUTE_PUSH",
    "FINGER_POSE",
    "JOINT_STATES",
    "LIST_MODELS",
    "LOAD_MODEL",
    "MODEL_UPDATE",
    "OBJECT_INFO",
    "OBJECT_POSE",
    "OBJECT_POSE_EXACT",
    "PREDICTED_PATH",
    "PREDICTION",
    "PREDICTION_MARKERS",
    "PREDICT_PUSH",
    "PREDICT_PUSHES",
    "PUSH_EVENT",
    "PUSH_TO_GOAL",
    "RESET_OBJECT",
    "RETRAIN",
    "STOP",
    "TABLE_FRAME",
    "TRACK_STATE",
]

#: The frame every pose is in: z = 0 on the table surface (docs/frames.md).
TABLE_FRAME = "table"

# -- topics in bags and on the live system
FINGER_POSE = "/pushpredict/finger_pose"
OBJECT_POSE = "/pushpredict/object_pose"
#: Exact (simulator) object poses: bags of simulated pushes, and the fake rig behind the tracker.
OBJECT_POSE_EXACT = "/pushpredict/object_pose_exact"
JOINT_STATES = "/joint_states"
CAMERA_IMAGE = "/camera/image_raw"
CAMERA_INFO = "/camera/camera_info"
#: Bags only: JSON ``start`` / ``end`` markers that cut the pose streams into episodes.
EPISODE_MARKER = "/pushpredict/episode"

# -- topics of the live system
OBJECT_INFO = "/pushpredict/object_info"
PUSH_EVENT = "/pushpredict/push_event"
EPISODES = "/pushpredict/episodes"
MODEL_UPDATE = "/pushpredict/model_update"
PREDICTION = "/pushpredict/prediction"
PREDICTED_PATH = "/pushpredict/predicted_path"
PREDICTION_MARKERS = "/pushpredict/prediction_markers"
TRACK_STATE = "/pushpredict/track_state"

# -- services and actions
EXECUTE_PUSH = "/pushpredict/execute_push"
#: action PushToGoal of the planner node
PUSH_TO_GOAL = "/pushpredict/push_to_goal"
STOP = "/pushpredict/stop"
RESET_OBJECT = "/pushpredict/reset_object"
PREDICT_PUSH = "/pushpredict/predict_push"
#: batch service PredictPushes (many candidate pushes) and its candidate markers topic
PREDICT_PUSHES = "/pushpredict/predict_pushes"
CANDIDATE_MARKERS = "/pushpredict/candidate_markers"
LIST_MODELS = "/pushpredict/list_models"
LOAD_MODEL = "/pushpredict/load_model"
RETRAIN = "/pushpredict/retrain"
