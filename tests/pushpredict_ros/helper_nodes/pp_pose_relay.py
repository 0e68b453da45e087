"""Test node: a tracker that loses the object.  It relays the arm driver's object pose from
``/pp_hidden/object_pose`` to the suite's object-pose topic until the first push starts
(``event: start`` on the push-event topic), then publishes nothing more."""

import json

import rclpy
from geometry_msgs.msg import PoseStamped
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import String

from pushpredict_ros import common as C

HIDDEN = "/pp_hidden/object_pose"


class Relay(Node):
    def __init__(self) -> None:
        super().__init__("pp_pose_relay")
        self.lost = False
        self.pub = self.create_publisher(PoseStamped, C.OBJECT_POSE, C.STATE_QOS)
        self.create_subscription(PoseStamped, HIDDEN, self._pose, C.STATE_QOS)
        self.create_subscription(String, C.PUSH_EVENT, self._event, C.EVENT_QOS)

    def _pose(self, msg: PoseStamped) -> None:
        if not self.lost:
            self.pub.publish(msg)

    def _event(self, msg: String) -> None:
        if json.loads(msg.data).get("event") == "start" and not self.lost:
            self.lost = True
            print("lost the object", flush=True)


def main() -> None:
    rclpy.init()
    node = Relay()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
