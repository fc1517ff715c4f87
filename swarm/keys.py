"""Every zenoh key expression of the wire contract (docs/architecture.md, "Wire contract").

No other module types a key: build them here. Keys are lowercase, slash separated, with no
leading or trailing slash. ``ns`` is the scenario's namespace.
"""

from __future__ import annotations

from typing import Literal

from swarm.errors import Rejected

__all__ = [
    "Role",
    "agent_id_of",
    "alive",
    "alive_of",
    "all_alive",
    "all_cmds",
    "all_keys",
    "all_poses",
    "all_sense",
    "all_stats",
    "cmd",
    "control",
    "goal",
    "history",
    "member_of",
    "odom",
    "pose",
    "sense",
    "stats",
    "truth",
]

Role = Literal["agent", "leader", "world", "observer", "launch"]


def pose(ns: str, agent_id: int) -> str:
    """Agent ``agent_id``'s own pose, written by that agent."""
    return f"{ns}/agent/{agent_id}/pose"


def all_poses(ns: str) -> str:
    return f"{ns}/agent/*/pose"


def cmd(ns: str, agent_id: int) -> str:
    """Agent ``agent_id``'s velocity command, written by that agent, read by the world."""
    return f"{ns}/agent/{agent_id}/cmd"


def all_cmds(ns: str) -> str:
    return f"{ns}/agent/*/cmd"


def odom(ns: str, agent_id: int) -> str:
    """Odometry of robot ``agent_id``, written by the world, read by that agent only."""
    return f"{ns}/agent/{agent_id}/odom"


def sense(ns: str, agent_id: int) -> str:
    """Range-sensing query of agent ``agent_id``, served by the world."""
    return f"{ns}/sense/{agent_id}"


def all_sense(ns: str) -> str:
    return f"{ns}/sense/*"


def truth(ns: str) -> str:
    """Ground truth of the whole swarm, written by the world, read by the observer."""
    return f"{ns}/world/truth"


def history(ns: str) -> str:
    """The world's recent ground truth, served on request (a queryable): an observer that
    missed ticks (it restarted, or the router did) asks for them, ``from=K;to=L``."""
    return f"{ns}/world/history"


def goal(ns: str) -> str:
    """The leader's goal, written by an operator."""
    return f"{ns}/leader/goal"


def alive(ns: str, role: Role, agent_id: int = 0) -> str:
    """Liveliness token of one process; world, observer and launch use id 0."""
    return f"{ns}/alive/{role}/{agent_id}"


def all_alive(ns: str) -> str:
    return f"{ns}/alive/**"


def control(ns: str) -> str:
    """Run control (start / stop), written by launch."""
    return f"{ns}/run/control"


def stats(ns: str, role: Role, agent_id: int = 0) -> str:
    """Drop counters of one process, written by that process, read by the observer."""
    return f"{ns}/stats/{role}/{agent_id}"


def all_stats(ns: str) -> str:
    return f"{ns}/stats/**"


def all_keys(ns: str) -> str:
    """Every key of the namespace (what the observer may read; access rules)."""
    return f"{ns}/**"


def alive_of(ns: str, role: Role) -> str:
    """Every liveliness token of one role."""
    return f"{ns}/alive/{role}/*"


def agent_id_of(ns: str, key: str) -> int:
    """The id in ``{ns}/agent/{i}/...``, ``{ns}/sense/{i}``, ``{ns}/alive/{role}/{i}`` or
    ``{ns}/stats/{role}/{i}``.

    Raises:
        ValueError: the key is not in ``ns`` or has no integer id where one is expected.
    """
    if not key.startswith(ns + "/"):
        raise ValueError(f"key {key!r} is not in namespace {ns!r}")
    parts = key[len(ns) + 1 :].split("/")
    pos = {"agent": 1, "sense": 1, "alive": 2, "stats": 2}.get(parts[0])
    if pos is None or pos >= len(parts) or not parts[pos].isdigit():
        raise ValueError(f"no agent id in key {key!r}")
    return int(parts[pos])


def member_of(ns: str, key: str, n: int) -> int:
    """The id i of a member's key (:func:`agent_id_of`) in a swarm of ``n``.

    Raises:
        Rejected: ``bad_key`` (no id in the key) or ``unknown_id`` (i not in 0..n−1).
    """
    try:
        i = agent_id_of(ns, key)
    except ValueError as exc:
        raise Rejected("bad_key", str(exc)) from None
    if not 0 <= i < n:
        raise Rejected("unknown_id", f"no member {i} in a swarm of {n}")
    return i
