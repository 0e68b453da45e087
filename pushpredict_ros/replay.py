"""Publish a recorded dataset's topics so the trainer and predictor run offline on it.

``pushpredict replay BAG [--rate R]``: BAG is one bag (``.mcap`` file or rosbag2 folder) or a
recorder dataset folder (``episode_*.mcap``). Every message of every topic is published in
time order with its original stamps, ``R`` times faster than recorded (``R = 0``: as fast as
possible), re-using the bytes (rosbags reads CDR that rclpy deserialises). Each complete
episode of a pushpredict bag is also published as a PushEpisode on ``/pushpredict/episodes``
when its end marker is reached, which is what the trainer learns from.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pushpredict_core.errors import BagError, ValidationError
from pushpredict_data.bags import read_episodes
from pushpredict_data.dataset import dataset_files
from pushpredict_data.names import EPISODE_MARKER
from pushpredict_ros import common as C

_LATCH_TOPICS = {C.OBJECT_INFO}


@dataclass
class ReplayStats:
    messages: int = 0
    episodes: int = 0
    files: int = 0
    wall_s: float = 0.0


def _msg_class(msgtype: str) -> Any:
    pkg, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def replay(
    path: str | Path, node: Any, *, rate: float = 1.0, loop_wait: float = 1.0
) -> ReplayStats:
    """Publish the bag(s) at ``path`` from ``node`` (an rclpy node); returns counts.

    ``loop_wait`` s are waited after creating the publishers so that subscribers match.
    """
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader

    from pushpredict_ros.conversions import episode_msg

    if not (rate >= 0):
        raise ValidationError(f"--rate: must be >= 0 (0 = as fast as possible), got {rate}")
    stats = ReplayStats()
    pubs: dict[str, Any] = {}
    from pushpredict_interfaces.msg import PushEpisode

    ep_pub = node.create_publisher(PushEpisode, C.EPISODES, C.EPISODE_QOS)
    t_wall0 = time.monotonic()
    waited = False
    for f in dataset_files(path):
        episodes = read_episodes(f)
        ends = 0
        try:
            reader = AnyReader([f])
            reader.open()
        except Exception as exc:  # rosbags raises several unrelated classes
            raise BagError(f"{f}: not a readable bag ({type(exc).__name__}: {exc})") from exc
        try:
            for conn in reader.connections:
                if conn.topic not in pubs:
                    qos = C.LATCHED_QOS if conn.topic in _LATCH_TOPICS else C.STATE_QOS
                    pubs[conn.topic] = (
                        node.create_publisher(_msg_class(conn.msgtype), conn.topic, qos),
                        _msg_class(conn.msgtype),
                    )
            if not waited:
                time.sleep(loop_wait)
                waited = True
            t_bag0: int | None = None
            t_play0 = time.monotonic()
            for conn, t_ns, raw in reader.messages():
                if t_bag0 is None:
                    t_bag0 = t_ns
                if rate > 0:
                    lag = (t_ns - t_bag0) * 1e-9 / rate - (time.monotonic() - t_play0)
                    if lag > 0:
                        time.sleep(lag)
                pub, cls = pubs[conn.topic]
                msg = deserialize_message(bytes(raw), cls)
                pub.publish(msg)
                stats.messages += 1
                if conn.topic == EPISODE_MARKER:
                    try:
                        marker = json.loads(msg.data)
                    except ValueError:
                        continue
                    if marker.get("event") == "end" and ends < len(episodes):
                        ep = episodes[ends]
                        ep_id = str(ep.params.get("push_id") or f"bag:{f}:{ends}")
                        ep_pub.publish(episode_msg(ep, episode_id=ep_id))
                        ends += 1
                        stats.episodes += 1
        finally:
            reader.close()
        stats.files += 1
    stats.wall_s = time.monotonic() - t_wall0
    return stats


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: ``pushpredict replay BAG [--rate R]``."""
    parser = argparse.ArgumentParser(prog="pushpredict replay", description=__doc__)
    parser.add_argument("bag")
    parser.add_argument("--rate", type=float, default=1.0)
    args = parser.parse_args(argv)
    return run(args.bag, args.rate)


def run(bag: str, rate: float) -> int:
    import rclpy
    from rclpy.node import Node

    from pushpredict_ros.ros_env import ensure_local_discovery

    if not Path(bag).exists():
        raise BagError(f"{bag}: no such file or folder")
    ensure_local_discovery()
    rclpy.init()
    try:
        node = Node("pushpredict_replay")
        stats = replay(bag, node, rate=rate)
        time.sleep(0.5)  # let the last reliable messages go out
        print(
            f"replayed {stats.messages} messages, {stats.episodes} episodes from {stats.files} file(s) "
            f"in {stats.wall_s:.1f} s"
        )
        node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
