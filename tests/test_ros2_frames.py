"""The bridge's frames and command mapping (world.ros2, pure functions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm.control import wrap
from world.ros2 import compose, quaternion_of_yaw, topic, twist_of, yaw_of

pytestmark = pytest.mark.ros2

angles = st.floats(-10.0, 10.0)
coords = st.floats(-50.0, 50.0)


@given(angles, st.floats(0.5, 2.0))
def test_yaw_of_a_yaw_quaternion_is_the_yaw_whatever_its_norm(yaw: float, norm: float) -> None:
    got = yaw_of(*(norm * c for c in quaternion_of_yaw(yaw)))
    assert math.isclose(math.cos(got), math.cos(yaw), abs_tol=1e-9)
    assert math.isclose(math.sin(got), math.sin(yaw), abs_tol=1e-9)


@given(coords, coords, angles, coords, coords, angles)
def test_compose_maps_odometry_from_the_start_pose_into_the_world(
    x0: float, y0: float, t0: float, x: float, y: float, yaw: float
) -> None:
    """A robot that drove (x, y) in its odom frame from start (x0, y0, θ0): the world sees it
    at p0 + R(θ0) (x, y), heading θ0 + yaw; the origin is the start itself."""
    xw, yw, tw = compose((x0, y0, t0), x, y, yaw)
    assert math.isclose(math.hypot(xw - x0, yw - y0), math.hypot(x, y), abs_tol=1e-9)
    c, s = math.cos(t0), math.sin(t0)
    assert math.isclose(xw, x0 + c * x - s * y, abs_tol=1e-9)
    assert math.isclose(yw, y0 + s * x + c * y, abs_tol=1e-9)
    assert -math.pi < tw <= math.pi
    assert math.isclose(math.cos(tw), math.cos(t0 + yaw), abs_tol=1e-9)
    assert math.isclose(math.sin(tw), math.sin(t0 + yaw), abs_tol=1e-9)
    assert compose((x0, y0, t0), 0.0, 0.0, 0.0)[:2] == (x0, y0)


@given(coords, coords, angles)
def test_a_world_velocity_in_the_body_frame_points_the_same_way_in_the_world(
    vx: float, vy: float, theta: float
) -> None:
    """Single integrator: (vx, vy) world frame rotated by −θ; the robot rotates it back."""
    bx, by, wz = twist_of((vx, vy), theta, unicycle=False, max_speed=0.0, max_turn_rate=0.0)
    assert wz == 0.0
    c, s = math.cos(theta), math.sin(theta)
    assert math.isclose(c * bx - s * by, vx, abs_tol=1e-9)
    assert math.isclose(s * bx + c * by, vy, abs_tol=1e-9)


@given(st.floats(-100.0, 100.0))
def test_wrap_keeps_the_angle_and_lands_in_minus_pi_to_pi(a: float) -> None:
    w = wrap(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_commands_are_clamped_as_the_world_clamps_them() -> None:
    bx, by, _ = twist_of((3.0, 4.0), 0.0, unicycle=False, max_speed=1.0, max_turn_rate=0.0)
    assert np.allclose((bx, by), (0.6, 0.8))  # scaled: the direction is kept
    assert twist_of((-2.0, 5.0), 1.0, unicycle=True, max_speed=0.5, max_turn_rate=2.0) == (
        -0.5,
        0.0,
        2.0,
    )
    assert twist_of((0.3, -0.7), 1.0, unicycle=True, max_speed=0.0, max_turn_rate=0.0) == (
        0.3,
        0.0,
        -0.7,
    )  # v forward, ω, no strafing


def test_topic_templates_take_the_robot_id() -> None:
    assert topic("/robot{i}/cmd_vel", 3) == "/robot3/cmd_vel"
    assert topic("/tb3_{i}/odom", 0) == "/tb3_0/odom"
