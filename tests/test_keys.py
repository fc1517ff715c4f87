"""Key expressions (docs/architecture.md, "Wire contract"): valid, canonical, matched by their
patterns, ids parsed back."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import zenoh

from swarm import keys

NAMESPACES = ["zswarm", "lab/run-3", "test_ns"]
ROLES: list[keys.Role] = ["agent", "leader", "world", "observer", "launch"]


def _concrete(ns: str) -> dict[str, str]:
    """One key of every builder, by a readable name."""
    return {
        "pose": keys.pose(ns, 3),
        "cmd": keys.cmd(ns, 3),
        "odom": keys.odom(ns, 3),
        "sense": keys.sense(ns, 3),
        "truth": keys.truth(ns),
        "history": keys.history(ns),
        "goal": keys.goal(ns),
        "control": keys.control(ns),
        **{f"alive-{r}": keys.alive(ns, r, 3) for r in ROLES},
        **{f"stats-{r}": keys.stats(ns, r, 3) for r in ROLES},
    }


def _patterns(ns: str) -> dict[str, str]:
    return {
        "all_poses": keys.all_poses(ns),
        "all_cmds": keys.all_cmds(ns),
        "all_sense": keys.all_sense(ns),
        "all_alive": keys.all_alive(ns),
        "all_stats": keys.all_stats(ns),
        "all_keys": keys.all_keys(ns),
        **{f"alive_of-{r}": keys.alive_of(ns, r) for r in ROLES},
    }


@pytest.mark.parametrize("ns", NAMESPACES)
def test_keys_are_valid_canonical_key_exprs(ns: str) -> None:
    for name, key in {**_concrete(ns), **_patterns(ns)}.items():
        assert not key.startswith("/"), name
        assert not key.endswith("/"), name
        assert "//" not in key, name
        assert key == key.lower(), name
        assert str(zenoh.KeyExpr(key)) == key, name  # zenoh accepts it as is (canonical)
        assert key.startswith(ns + "/"), name


@pytest.mark.parametrize("ns", NAMESPACES)
def test_keys_concrete_have_no_wildcards(ns: str) -> None:
    for name, key in _concrete(ns).items():
        assert "*" not in key, name
        assert "$" not in key, name


@pytest.mark.parametrize("ns", NAMESPACES)
def test_keys_distinct(ns: str) -> None:
    concrete = list(_concrete(ns).values())
    assert len(set(concrete)) == len(concrete)
    per_agent: list[Callable[[str, int], str]] = [keys.pose, keys.cmd, keys.odom, keys.sense]
    for build in per_agent:
        assert build(ns, 1) != build(ns, 2)


@pytest.mark.parametrize("ns", NAMESPACES)
@pytest.mark.parametrize("agent_id", [0, 1, 8, 123])
def test_keys_patterns_include_concrete_keys(ns: str, agent_id: int) -> None:
    cases = [
        (keys.all_poses(ns), keys.pose(ns, agent_id)),
        (keys.all_cmds(ns), keys.cmd(ns, agent_id)),
        (keys.all_sense(ns), keys.sense(ns, agent_id)),
        *[(keys.all_alive(ns), keys.alive(ns, r, agent_id)) for r in ROLES],
        *[(keys.alive_of(ns, r), keys.alive(ns, r, agent_id)) for r in ROLES],
        *[(keys.all_stats(ns), keys.stats(ns, r, agent_id)) for r in ROLES],
        *[(keys.all_keys(ns), key) for key in _concrete(ns).values()],
    ]
    for pattern, key in cases:
        assert zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)), (pattern, key)


@pytest.mark.parametrize("ns", NAMESPACES)
def test_keys_patterns_exclude_other_topics(ns: str) -> None:
    def inc(pattern: str, key: str) -> bool:
        return bool(zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(key)))

    assert not inc(keys.all_poses(ns), keys.cmd(ns, 1))
    assert not inc(keys.all_poses(ns), keys.odom(ns, 1))
    assert not inc(keys.all_cmds(ns), keys.pose(ns, 1))
    assert not inc(keys.all_sense(ns), keys.pose(ns, 1))
    assert not inc(keys.alive_of(ns, "agent"), keys.alive(ns, "leader", 1))
    assert not inc(keys.all_alive(ns), keys.stats(ns, "agent", 1))
    assert not inc(keys.all_stats(ns), keys.alive(ns, "agent", 1))
    assert not inc(keys.all_poses(ns), keys.pose("elsewhere", 1))
    assert not inc(keys.all_alive(ns), keys.alive("elsewhere", "agent", 1))


@pytest.mark.parametrize("ns", NAMESPACES)
@pytest.mark.parametrize("agent_id", [0, 7, 42])
def test_keys_agent_id_of_round_trips(ns: str, agent_id: int) -> None:
    built = [
        keys.pose(ns, agent_id),
        keys.cmd(ns, agent_id),
        keys.odom(ns, agent_id),
        keys.sense(ns, agent_id),
        *[keys.alive(ns, r, agent_id) for r in ROLES],
        *[keys.stats(ns, r, agent_id) for r in ROLES],
    ]
    for key in built:
        assert keys.agent_id_of(ns, key) == agent_id, key


@pytest.mark.parametrize(
    "key",
    [
        "other/agent/3/pose",  # another namespace
        "zswarmx/agent/3/pose",  # a namespace that merely starts the same
        "zswarm",  # the namespace alone
        "zswarm/world/truth",  # a key without an id
        "zswarm/leader/goal",
        "zswarm/run/control",
        "zswarm/agent/x/pose",  # a non-integer id
        "zswarm/agent/-1/pose",
        "zswarm/agent/*/pose",  # a pattern, not a key
        "zswarm/agent",  # the id is missing
        "zswarm/alive/agent",
        "zswarm/stats/world",
        "zswarm/sense",
    ],
)
def test_keys_agent_id_of_rejects_foreign_keys(key: str) -> None:
    with pytest.raises(ValueError, match=r"namespace|no agent id"):
        keys.agent_id_of("zswarm", key)


def test_keys_agent_id_of_multi_chunk_namespace() -> None:
    assert keys.agent_id_of("lab/run-3", keys.pose("lab/run-3", 5)) == 5
    with pytest.raises(ValueError, match="namespace"):
        keys.agent_id_of("lab/run-3", keys.pose("lab/run-4", 5))
    with pytest.raises(ValueError, match="no agent id"):
        keys.agent_id_of("lab", keys.pose("lab/run-3", 5))


def test_member_of_names_the_reason_a_key_is_refused() -> None:
    from swarm.errors import Rejected

    assert keys.member_of("zswarm", keys.cmd("zswarm", 3), 9) == 3
    assert keys.member_of("zswarm", keys.sense("zswarm", 0), 9) == 0
    with pytest.raises(Rejected) as unknown:
        keys.member_of("zswarm", keys.cmd("zswarm", 9), 9)
    assert unknown.value.reason == "unknown_id"
    for key in ("zswarm/agent/x/cmd", "other/agent/1/cmd", "zswarm/agent"):
        with pytest.raises(Rejected) as bad:
            keys.member_of("zswarm", key, 9)
        assert bad.value.reason == "bad_key"
