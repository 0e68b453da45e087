"""Names, QoS profiles and the process entry point shared by the pushpredict nodes.

Topic, service and action names are absolute (``/pushpredict/...``) so that nodes started in
separate processes meet without remapping; each node takes its topic names as parameters too.
They are defined once, in :mod:`pushpredict_data.names`, and re-exported here.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

from pushpredict_core.errors import PushPredictError, ValidationError

# Topic, service, action and frame names (TABLE_FRAME, FINGER_POSE, PREDICT_PUSH, ...) are
# owned by pushpredict_data.names and re-exported here, so nodes write ``C.FINGER_POSE``.
from pushpredict_data.names import *  # noqa: F403

#: Poses and joint states: reliable, a deep queue (the recorder needs every sample).
STATE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Push start/end events: reliable, for whoever listens now (a restarted recorder must not
#: receive old events).
EVENT_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Finished episodes and predictions: reliable and transient-local (the last 100 reach a
#: subscriber that matched late, e.g. a trainer that starts while the recorder already publishes).
EPISODE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Predictions (path, markers): the latest one also reaches a late subscriber such as RViz.
PREDICTION_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Slowly changing facts a late joiner must still get (object info, latest model).
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
#: Service requests and responses: reliable, a deep queue, so that a burst of concurrent calls
#: waits for a worker thread instead of being dropped (the default depth is 10).
SERVICE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
#: Camera frames: best effort, shallow (sensor data).
SENSOR_QOS = qos_profile_sensor_data


def run_node(
    factory: Callable[[], Any], argv: Sequence[str] | None = None, *, threads: int = 4
) -> int:
    """Start rclpy with local discovery, spin the node ``factory()`` on a multi-threaded
    executor until Ctrl-C / SIGTERM, then clean up. Returns the process exit code.

    A :class:`PushPredictError` raised while building the node (bad parameter), or a parameter
    given that the node does not have (:func:`~pushpredict_ros.params.unknown_overrides`), is
    printed as one line and gives exit code 2.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    from pushpredict_ros.params import unknown_overrides, unknown_parameters_message
    from pushpredict_ros.ros_env import ensure_local_discovery

    ensure_local_discovery()
    rclpy.init(args=list(argv) if argv is not None else sys.argv)
    node = None
    code = 0
    try:
        node = factory()
        unknown = unknown_overrides(node)
        if unknown:
            raise ValidationError(f"node {node.get_name()}: {unknown_parameters_message(node, unknown)}")
        executor = MultiThreadedExecutor(num_threads=threads)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except PushPredictError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
