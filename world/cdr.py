"""The few ROS 2 messages the bridge and the rehearsal robots exchange, as CDR bytes.

rclpy turns every message into Python objects field by field; for an Odometry (two 36-double
covariances) that is much of the CPU of receiving it (BENCHMARKS.md, "What one ROS 2 message
received costs"). rclpy takes and gives serialized bytes as well (``raw=True`` subscriptions;
``publish(bytes)``), so these functions pack and unpack exactly the fields used, with
``struct``. Pure Python: no rclpy.

Layout (XCDR1, what every ROS 2 RMW puts on the wire): a 4-byte encapsulation header (``00
01 00 00`` little endian, ``00 00 00 00`` big endian), then the fields in order, each aligned
to its own size relative to the end of that header; a string is a uint32 length counting its
NUL, the bytes, the NUL. ``tests/test_cdr.py`` checks every function against rclpy's own
serialization.
"""

from __future__ import annotations

import struct

__all__ = [
    "CdrError",
    "odometry",
    "pose_of_odometry",
    "pose_of_pose_stamped",
    "pose_stamped",
    "twist",
    "twist_stamped",
    "velocity_of_twist",
    "velocity_of_twist_stamped",
]

LITTLE = b"\x00\x01\x00\x00"
_SIX = struct.Struct("<6d")
_COV_ZERO = bytes(36 * 8)


class CdrError(ValueError):
    """Bytes that are not the message expected (too short, or a bad encapsulation)."""


def _endian(buf: bytes) -> str:
    if len(buf) < 4 or buf[0] != 0 or buf[1] not in (0, 1):
        raise CdrError("not a CDR encapsulation")
    return "<" if buf[1] == 1 else ">"


def _align(off: int, n: int) -> int:
    """``off`` (from the start of ``buf``) rounded up so that off - 4 is a multiple of n."""
    return off + (-(off - 4) % n)


def _skip_header(buf: bytes, e: str, off: int = 4) -> int:
    """The offset after a std_msgs/Header (stamp, frame_id) at ``off``."""
    try:
        (length,) = struct.unpack_from(e + "I", buf, off + 8)
    except struct.error:
        raise CdrError("truncated header") from None
    return off + 12 + int(length)


def _skip_string(buf: bytes, e: str, off: int) -> int:
    off = _align(off, 4)
    try:
        (length,) = struct.unpack_from(e + "I", buf, off)
    except struct.error:
        raise CdrError("truncated string") from None
    return off + 4 + int(length)


def _doubles(buf: bytes, e: str, off: int, n: int) -> tuple[float, ...]:
    try:
        return struct.unpack_from(f"{e}{n}d", buf, _align(off, 8))
    except struct.error:
        raise CdrError("truncated message") from None


def _string(s: str) -> bytes:
    raw = s.encode() + b"\x00"
    return struct.pack("<I", len(raw)) + raw


def _pad(body: bytearray, n: int) -> None:
    body.extend(bytes(-len(body) % n))


def _header(sec: int, nanosec: int, frame_id: str) -> bytearray:
    body = bytearray(struct.pack("<iI", sec, nanosec))
    body += _string(frame_id)
    return body


# ---- decoding -------------------------------------------------------------------------------
def velocity_of_twist(buf: bytes) -> tuple[float, float, float]:
    """(linear.x, linear.y, angular.z) of a geometry_msgs/msg/Twist."""
    lx, ly, _lz, _ax, _ay, az = _doubles(buf, _endian(buf), 4, 6)
    return lx, ly, az


def velocity_of_twist_stamped(buf: bytes) -> tuple[float, float, float]:
    """(linear.x, linear.y, angular.z) of a geometry_msgs/msg/TwistStamped."""
    e = _endian(buf)
    lx, ly, _lz, _ax, _ay, az = _doubles(buf, e, _skip_header(buf, e), 6)
    return lx, ly, az


def stamp_of(buf: bytes) -> float:
    """The header stamp [s] of a stamped message (Odometry, PoseStamped, TwistStamped)."""
    try:
        sec, nanosec = struct.unpack_from(_endian(buf) + "iI", buf, 4)
    except struct.error:
        raise CdrError("truncated header") from None
    return float(sec) + 1e-9 * float(nanosec)


def pose_of_odometry(buf: bytes) -> tuple[float, ...]:
    """(x, y, z, qx, qy, qz, qw) of a nav_msgs/msg/Odometry's pose.pose."""
    e = _endian(buf)
    return _doubles(buf, e, _skip_string(buf, e, _skip_header(buf, e)), 7)


def pose_of_pose_stamped(buf: bytes) -> tuple[float, ...]:
    """(x, y, z, qx, qy, qz, qw) of a geometry_msgs/msg/PoseStamped's pose."""
    e = _endian(buf)
    return _doubles(buf, e, _skip_header(buf, e), 7)


# ---- encoding (little endian) ---------------------------------------------------------------
def twist(lx: float, ly: float, az: float) -> bytes:
    """A geometry_msgs/msg/Twist with linear (lx, ly, 0) and angular (0, 0, az)."""
    return LITTLE + _SIX.pack(lx, ly, 0.0, 0.0, 0.0, az)


def twist_stamped(sec: int, nanosec: int, frame_id: str, lx: float, ly: float, az: float) -> bytes:
    """A geometry_msgs/msg/TwistStamped (see :func:`twist`)."""
    body = _header(sec, nanosec, frame_id)
    _pad(body, 8)
    body += _SIX.pack(lx, ly, 0.0, 0.0, 0.0, az)
    return LITTLE + bytes(body)


def pose_stamped(
    sec: int, nanosec: int, frame_id: str, x: float, y: float, qz: float, qw: float
) -> bytes:
    """A geometry_msgs/msg/PoseStamped at (x, y, 0), orientation (0, 0, qz, qw)."""
    body = _header(sec, nanosec, frame_id)
    _pad(body, 8)
    body += struct.pack("<7d", x, y, 0.0, 0.0, 0.0, qz, qw)
    return LITTLE + bytes(body)


def odometry(
    sec: int,
    nanosec: int,
    frame_id: str,
    child_frame_id: str,
    x: float,
    y: float,
    qz: float,
    qw: float,
    vx: float,
    vy: float,
    wz: float,
) -> bytes:
    """A nav_msgs/msg/Odometry: pose (x, y, 0) with orientation (0, 0, qz, qw), twist linear
    (vx, vy, 0) and angular (0, 0, wz), zero covariances."""
    body = _header(sec, nanosec, frame_id)
    _pad(body, 4)
    body += _string(child_frame_id)
    _pad(body, 8)
    body += struct.pack("<7d", x, y, 0.0, 0.0, 0.0, qz, qw)
    body += _COV_ZERO
    body += _SIX.pack(vx, vy, 0.0, 0.0, 0.0, wz)
    body += _COV_ZERO
    return LITTLE + bytes(body)
