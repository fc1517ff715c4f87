"""Import layering (docs/architecture.md, "Layering"), by an AST scan of every module."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["swarm", "agent", "leader", "world", "observer", "zswarm"]
PROCESS_PACKAGES = {"agent", "leader", "world", "observer"}
SWARM_THIRD_PARTY = {"numpy", "msgspec", "zenoh"}


def imports_of(source: str, package: str) -> set[str]:
    """Top-level names of every module imported by ``source`` (in any scope, including
    ``TYPE_CHECKING`` blocks and function bodies); relative imports count as ``package``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                found.add(package)
            elif node.module:
                found.add(node.module.split(".")[0])
    found.discard("__future__")
    return found


def _modules() -> dict[str, tuple[str, set[str]]]:
    """{relative path: (package, imported top-level names)} of every .py in PACKAGES."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            rel = str(path.relative_to(ROOT))
            out[rel] = (package, imports_of(path.read_text(encoding="utf-8"), package))
    return out


MODULES = _modules()


def _violations(rule: str) -> list[str]:
    bad = []
    for rel, (package, names) in MODULES.items():
        for name in sorted(names):
            if _forbidden(rule, package, name):
                bad.append(f"{rel} imports {name}")
    return bad


def _forbidden(rule: str, package: str, name: str) -> bool:
    if rule == "process":
        return (
            package in PROCESS_PACKAGES
            and name != package
            and (name in PROCESS_PACKAGES or name == "zswarm")
        )
    if rule == "swarm-leaf":
        return package == "swarm" and name in set(PACKAGES) - {"swarm"}
    if rule == "rerun":
        return name == "rerun" and package != "observer"
    if rule == "matplotlib":
        return name == "matplotlib" and package != "observer"
    if rule == "agent-deps":
        return package == "agent" and name in {"rerun", "scipy"}
    if rule == "swarm-deps":
        return (
            package == "swarm"
            and name != "swarm"
            and not (name in sys.stdlib_module_names or name in SWARM_THIRD_PARTY)
        )
    raise AssertionError(rule)


def test_layering_scan_finds_the_packages() -> None:
    for package in ["swarm", "agent", "world", "observer", "zswarm"]:
        assert any(p == package for p, _ in MODULES.values()), package
    assert "swarm/control.py" in MODULES
    assert "numpy" in MODULES["swarm/control.py"][1]


def test_layering_scanner_sees_every_import_form() -> None:
    source = (
        "from __future__ import annotations\n"
        "import os.path, rerun as rr\n"
        "from typing import TYPE_CHECKING\n"
        "from . import sibling\n"
        "if TYPE_CHECKING:\n"
        "    from world.sim import simulate\n"
        "def f():\n"
        "    import scipy.integrate\n"
    )
    assert imports_of(source, "agent") == {"os", "rerun", "typing", "agent", "world", "scipy"}


@pytest.mark.parametrize(
    ("rule", "package", "name", "forbidden"),
    [
        ("process", "agent", "world", True),
        ("process", "world", "zswarm", True),
        ("process", "observer", "observer", False),
        ("process", "zswarm", "world", False),  # zswarm is the composition root
        ("swarm-leaf", "swarm", "agent", True),
        ("swarm-leaf", "swarm", "swarm", False),
        ("rerun", "zswarm", "rerun", True),
        ("rerun", "observer", "rerun", False),
        ("matplotlib", "zswarm", "matplotlib", True),
        ("matplotlib", "observer", "matplotlib", False),
        ("agent-deps", "agent", "scipy", True),
        ("swarm-deps", "swarm", "scipy", True),
        ("swarm-deps", "swarm", "rerun", True),
        ("swarm-deps", "swarm", "tomllib", False),
        ("swarm-deps", "swarm", "zenoh", False),
    ],
)
def test_layering_rules_classify(rule: str, package: str, name: str, forbidden: bool) -> None:
    assert _forbidden(rule, package, name) is forbidden


def test_layering_process_packages_never_import_each_other_or_zswarm() -> None:
    assert _violations("process") == []


def test_layering_swarm_imports_no_sibling() -> None:
    assert _violations("swarm-leaf") == []


def test_layering_only_observer_imports_rerun() -> None:
    assert _violations("rerun") == []


def test_layering_only_observer_imports_matplotlib() -> None:
    assert _violations("matplotlib") == []
    users = {rel for rel, (_, names) in MODULES.items() if "matplotlib" in names}
    assert users == {"observer/figure.py"}  # and only lazily, in its functions


def test_layering_agent_imports_neither_rerun_nor_scipy() -> None:
    assert _violations("agent-deps") == []


ROS2_NAMES = {"rclpy", "geometry_msgs", "nav_msgs", "std_msgs", "builtin_interfaces"}
ROS2_MODULES = {"world/ros2.py", "world/ros2_robots.py"}


def test_layering_only_the_ros2_modules_import_rclpy() -> None:
    """The agents, world, observer and router never load the ROS 2 extra; the bridge and the
    rehearsal robots do, and their CLI (world/ros2_cli.py) only checks that it is there."""
    assert set(MODULES) >= ROS2_MODULES
    bad = [
        f"{rel} imports {name}"
        for rel, (_, names) in MODULES.items()
        for name in sorted(names & ROS2_NAMES)
        if rel not in ROS2_MODULES and not (rel == "world/ros2_cli.py" and name == "rclpy")
    ]
    assert bad == []
    assert "rclpy" in MODULES["world/ros2.py"][1]


def test_layering_swarm_imports_only_stdlib_numpy_msgspec_zenoh() -> None:
    assert _violations("swarm-deps") == []
