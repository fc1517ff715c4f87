"""world.cdr against rclpy's own serialization: the bytes the bridge and the robots exchange.

Compared field by field and in length, not byte for byte: the padding bytes rclpy (Fast DDS)
writes are whatever was in its buffer."""

from __future__ import annotations

import math
import struct
from typing import Any

import pytest
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from hypothesis import given
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message

from world import cdr

pytestmark = pytest.mark.ros2

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
frames = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_/0123456789", max_size=24)
stamps = st.tuples(st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1))


def same(ours: bytes, msg: Any) -> bool:
    """Our bytes are ``msg``: rclpy reads them back as it, and they are as long as rclpy's."""
    return bool(
        deserialize_message(ours, type(msg)) == msg and len(ours) == len(serialize_message(msg))
    )


@given(finite, finite, finite)
def test_cdr_twist_is_rclpys(lx: float, ly: float, az: float) -> None:
    m = Twist()
    m.linear.x, m.linear.y, m.angular.z = lx, ly, az
    assert same(cdr.twist(lx, ly, az), m)
    assert cdr.velocity_of_twist(serialize_message(m)) == (lx, ly, az)


@given(stamps, frames, finite, finite, finite)
def test_cdr_twist_stamped_is_rclpys(
    stamp: tuple[int, int], frame: str, lx: float, ly: float, az: float
) -> None:
    m = TwistStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.header.frame_id = frame
    m.twist.linear.x, m.twist.linear.y, m.twist.angular.z = lx, ly, az
    assert same(cdr.twist_stamped(*stamp, frame, lx, ly, az), m)
    assert cdr.velocity_of_twist_stamped(serialize_message(m)) == (lx, ly, az)


@given(stamps, frames, frames, finite, finite, st.floats(-math.pi, math.pi), finite, finite, finite)
def test_cdr_odometry_is_rclpys(
    stamp: tuple[int, int],
    frame: str,
    child: str,
    x: float,
    y: float,
    yaw: float,
    vx: float,
    vy: float,
    wz: float,
) -> None:
    qz, qw = math.sin(yaw / 2), math.cos(yaw / 2)
    m = Odometry()
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.header.frame_id, m.child_frame_id = frame, child
    m.pose.pose.position.x, m.pose.pose.position.y = x, y
    m.pose.pose.orientation.z, m.pose.pose.orientation.w = qz, qw
    m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.angular.z = vx, vy, wz
    raw = serialize_message(m)
    assert same(cdr.odometry(*stamp, frame, child, x, y, qz, qw, vx, vy, wz), m)
    assert cdr.pose_of_odometry(raw) == (x, y, 0.0, 0.0, 0.0, qz, qw)


@given(stamps, frames, finite, finite, st.floats(-math.pi, math.pi))
def test_cdr_pose_stamped_is_rclpys(
    stamp: tuple[int, int], frame: str, x: float, y: float, yaw: float
) -> None:
    qz, qw = math.sin(yaw / 2), math.cos(yaw / 2)
    m = PoseStamped()
    m.header.stamp.sec, m.header.stamp.nanosec = stamp
    m.header.frame_id = frame
    m.pose.position.x, m.pose.position.y = x, y
    m.pose.orientation.z, m.pose.orientation.w = qz, qw
    raw = serialize_message(m)
    assert same(cdr.pose_stamped(*stamp, frame, x, y, qz, qw), m)
    assert cdr.pose_of_pose_stamped(raw) == (x, y, 0.0, 0.0, 0.0, qz, qw)


def test_cdr_reads_a_full_odometry_and_big_endian() -> None:
    """Every field set (z, roll and pitch parts, covariances): the pose is read as it is."""
    m = Odometry()
    m.header.frame_id, m.child_frame_id = "odom", "base_link"
    p = m.pose.pose
    p.position.x, p.position.y, p.position.z = 1.5, -2.0, 0.25
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = 0.1, 0.2, 0.3, 0.9
    m.pose.covariance = [float(i) for i in range(36)]
    assert cdr.pose_of_odometry(serialize_message(m)) == (1.5, -2.0, 0.25, 0.1, 0.2, 0.3, 0.9)
    # a big-endian PoseStamped (another RMW may send one): stamp, frame "abc", pose
    big = (
        b"\x00\x00\x00\x00"
        + bytes(8)
        + struct.pack(">I", 4)
        + b"abc\x00"
        + struct.pack(">7d", 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)
    )
    assert cdr.pose_of_pose_stamped(big) == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x00\x01\x00", b"\x07\x01\x00\x00" + bytes(48), cdr.twist(1.0, 2.0, 3.0)[:30]],
)
def test_cdr_refuses_what_is_not_the_message(payload: bytes) -> None:
    with pytest.raises(cdr.CdrError):
        cdr.velocity_of_twist(payload)
    with pytest.raises(cdr.CdrError):
        cdr.pose_of_odometry(payload)
