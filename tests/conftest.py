"""Shared test settings: deterministic hypothesis runs, a seeded RNG that prints its seed, and
the fast tier (``pytest -m fast``): every test not marked integration, e2e, ros2, netns or
heavy, which may open no zenoh session and start no process (a fast test that tries fails)."""

from __future__ import annotations

import os
import subprocess
import zlib
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, settings

SLOW_MARKERS = {"integration", "e2e", "ros2", "netns", "heavy"}

# Derandomized so every run tries the same examples; no example database on disk.
settings.register_profile(
    "zswarm",
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("zswarm")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if not SLOW_MARKERS & {m.name for m in item.iter_markers()}:
            item.add_marker(pytest.mark.fast)


@pytest.fixture(autouse=True)
def _fast_tests_stay_in_process(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fast test that opens a zenoh session or starts a process fails, naming what it did:
    such a test belongs to the integration or e2e tier."""
    if request.node.get_closest_marker("fast") is None:
        return

    def refuse(what: str) -> Any:
        def refused(*args: Any, **kwargs: Any) -> Any:
            raise AssertionError(
                f"a fast test {what}: mark it integration (zenoh in process) or e2e (processes)"
            )

        return refused

    monkeypatch.setattr(zenoh, "open", refuse("opened a zenoh session"))
    monkeypatch.setattr(subprocess.Popen, "_execute_child", refuse("started a process"))
    monkeypatch.setattr(os, "fork", refuse("forked"))


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator seeded from the test's name, so a failure reproduces; prints its seed."""
    seed = zlib.crc32(request.node.nodeid.encode())
    print(f"rng seed = {seed}")
    return np.random.default_rng(seed)


# ---- fixtures of the integration and end-to-end tests --------------------------------------

# Whatever starts ROS 2 in a test keeps its DDS traffic on this machine (the bridge tests also
# give each test a domain of its own).
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
from collections.abc import Iterator  # noqa: E402

from support import SharedRun, Zswarm, free_port  # noqa: E402


@pytest.fixture
def namespace(request: pytest.FixtureRequest) -> str:
    """A key namespace of this test alone, so tests cannot see each other's traffic."""
    return f"t{os.getpid()}x{zlib.crc32(request.node.nodeid.encode()):08x}"


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def zswarm() -> Iterator[Zswarm]:
    z = Zswarm()
    try:
        yield z
    finally:
        z.close()


@pytest.fixture(scope="session")
def fig3_realtime(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SharedRun]:
    """fig3 in realtime, simulated world: the unicycle test's verdict and the bridge test's
    reference (60 s of wall time, once)."""
    from support import SCENARIOS

    run = SharedRun(
        (
            "run",
            str(SCENARIOS / "fig3.toml"),
            "--mode",
            "realtime",
            "--namespace",
            f"t{os.getpid()}fig3rt",
        ),
        tmp_path_factory.mktemp("fig3-realtime") / "rt",
    )
    try:
        yield run
    finally:
        run.close()
