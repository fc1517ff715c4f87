"""A ROS 2 node for the bridge tests, run as its own process:

    python tests/ros_peer.py transient-local-sub TOPIC   a Twist subscriber asking for
                                                         durability TRANSIENT_LOCAL: no
                                                         volatile publisher can match it

It prints ``ready`` once its subscription exists and spins until SIGINT or SIGTERM.
"""

from __future__ import annotations

import signal
import sys
import threading

import rclpy
from geometry_msgs.msg import Twist
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions


def main() -> int:
    kind, topic = sys.argv[1], sys.argv[2]
    assert kind == "transient-local-sub", kind
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("ros_peer", context=ctx)
    qos = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    node.create_subscription(Twist, topic, lambda _msg: None, qos)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    print("ready", flush=True)
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.1)
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
