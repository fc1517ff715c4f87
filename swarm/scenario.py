"""Scenario files (TOML), validated strictly: an unknown key or a bad value is a
:class:`ScenarioError` whose one-line message names the file and the field.

Schema (docs/architecture.md, "Scenario schema"): top level ``name``, ``namespace``,
``kinematics``, ``seed``; tables ``[graph]``, ``[agents]``, ``[potential]``, ``[leader]``,
``[run]``, ``[checks]``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Self

import numpy as np
import numpy.typing as npt

from swarm import graph, pairs
from swarm.errors import ScenarioError
from swarm.potentials import Potential

__all__ = ["AgentConfig", "Checks", "Leader", "RunConfig", "Scenario", "load_agent_config",
           "load_scenario", "parse_agent_config", "parse_scenario", "place_apart"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

# Far beyond any run (a day at 1 kHz); the batch simulator and the observer hold every tick,
# so a duration of 1e300 s must be refused here, not fail there with a traceback.
MAX_TICKS = 10**8

_NAMESPACE = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: timing and saturation."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    dt: float = 0.01                 # control period [s]
    duration: float = 30.0           # simulated time [s]
    max_speed: float = 0.0           # [m/s]; 0 means no saturation
    max_turn_rate: float = 0.0       # [rad/s], unicycle; 0 means no saturation

    @property
    def ticks(self) -> int:
        """Number of integration steps K; the run has states 0..K."""
        return max(1, round(self.duration / self.dt))


@dataclass(frozen=True)
class Checks:
    """``[checks]``: thresholds of the verdict."""

    min_distance: float = 0.0        # a pair closer than this [m] is a collision
    converged_speed: float = 1e-3    # max ‖u‖ at the end [m/s] for "converged"


@dataclass(frozen=True)
class Leader:
    """``[leader]``: the member that knows the goal (law (11))."""

    agent_id: int
    goal: tuple[float, float] | None = None
    epsilon: float = 0.01
    waypoints: tuple[tuple[float, float], ...] = ()
    mode: Literal["goal", "stationary"] = "goal"
    avoid: bool = False


class _Overrides:
    """``replace`` and validated ``with_run`` for the frozen configs (CLI overrides)."""

    run: RunConfig
    source: str

    def replace(self, **changes: Any) -> Self:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    def with_run(self, **changes: Any) -> Self:
        """A copy with ``[run]`` fields overridden, validated."""
        run = dataclasses.replace(self.run, **changes)
        _check_run(run, self.source)
        return dataclasses.replace(self, run=run)  # type: ignore[type-var]


@dataclass(frozen=True)
class Scenario(_Overrides):
    """A validated scenario. ``positions`` (N, 2) [m], ``headings`` (N,) [rad], ``edges``
    (E, 2) normalized (i < j)."""

    name: str
    positions: FloatArray
    headings: FloatArray
    edges: IntArray
    potential: Potential
    namespace: str = "zswarm"
    kinematics: Literal["single_integrator", "unicycle"] = "single_integrator"
    seed: int = 0
    leader: Leader | None = None
    run: RunConfig = field(default_factory=RunConfig)
    checks: Checks = field(default_factory=Checks)
    source: str = "<scenario>"

    @property
    def n(self) -> int:
        return len(self.positions)

    def neighbours(self) -> list[list[int]]:
        """N_i of every agent."""
        return graph.neighbours(self.n, self.edges)

    def member(self, agent_id: int) -> AgentConfig:
        """Member ``agent_id``'s own part of the scenario: all a robot's controller needs."""
        if not 0 <= agent_id < self.n:
            raise ScenarioError(f"{self.source}: agent {agent_id} does not exist "
                                f"(ids are 0..{self.n - 1})")
        return AgentConfig(agent_id=agent_id, neighbours=tuple(self.neighbours()[agent_id]),
                           potential=self.potential, namespace=self.namespace,
                           kinematics=self.kinematics, run=self.run,
                           source=f"{self.source} (agent {agent_id})")



@dataclass(frozen=True)
class AgentConfig(_Overrides):
    """One member's part of a scenario (``zswarm scenario agent-config``): its id, its
    communication set N_i, the potential, the rates and the kinematics; nothing of the
    others' positions or of the goal."""

    agent_id: int
    neighbours: tuple[int, ...]
    potential: Potential
    namespace: str = "zswarm"
    kinematics: Literal["single_integrator", "unicycle"] = "single_integrator"
    run: RunConfig = field(default_factory=RunConfig)
    source: str = "<agent config>"

    def to_toml(self) -> str:
        """The TOML that :func:`parse_agent_config` reads back to an equal config."""
        pot = self.potential
        gain = "k" if pot.kind == "log_barrier" else "h"
        return "\n".join([
            f"# zswarm agent config: {self.source}",
            f"agent_id = {self.agent_id}",
            f"namespace = {_toml_str(self.namespace)}",
            f"kinematics = {_toml_str(self.kinematics)}",
            f"neighbours = [{', '.join(map(str, self.neighbours))}]",
            "", "[potential]", f"kind = {_toml_str(pot.kind)}", f"d = {pot.d!r}",
            f"{gain} = {pot.gain!r}",
            "", "[run]", f"mode = {_toml_str(self.run.mode)}", f"dt = {self.run.dt!r}",
            f"duration = {self.run.duration!r}", f"max_speed = {self.run.max_speed!r}",
            f"max_turn_rate = {self.run.max_turn_rate!r}", ""])


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


class _Table:
    """Reads one TOML table, tracking which keys were used so unknown ones are errors."""

    def __init__(self, data: Mapping[str, Any], where: str, source: str) -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{source}: {where}: must be a table, got {type(data).__name__}")
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()

    def name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str, why: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.name(key)}: {why}")

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, check: Callable[[Any], Any], default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        try:
            return check(self.data[key])
        except (TypeError, ValueError) as exc:
            raise self.fail(key, str(exc)) from None

    def table(self, key: str, required: bool = False) -> _Table | None:
        self.used.add(key)
        if key not in self.data:
            if required:
                raise self.fail(key, "missing table")
            return None
        return _Table(self.data[key], self.name(key), self.source)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def _real(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TypeError(f"must be a number, got {type(v).__name__} {v!r}")
    if not math.isfinite(v):
        raise ValueError(f"must be finite, got {v!r}")
    return float(v)


def _positive(v: Any) -> float:
    x = _real(v)
    if x <= 0:
        raise ValueError(f"must be > 0, got {v!r}")
    return x


def _nonneg(v: Any) -> float:
    x = _real(v)
    if x < 0:
        raise ValueError(f"must be >= 0, got {v!r}")
    return x


def _int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"must be an integer, got {type(v).__name__} {v!r}")
    return v


def _str(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"must be a string, got {type(v).__name__} {v!r}")
    return v


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"must be true or false, got {v!r}")
    return v


def _choice(*options: str) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        s = _str(v)
        if s not in options:
            raise ValueError(f"must be one of {', '.join(map(repr, options))}, got {s!r}")
        return s
    return check


def _point(v: Any) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise TypeError(f"must be a pair [x, y], got {v!r}")
    return (_real(v[0]), _real(v[1]))


def _points(v: Any) -> list[tuple[float, float]]:
    if not isinstance(v, list):
        raise TypeError(f"must be a list of [x, y] pairs, got {type(v).__name__}")
    out = []
    for k, p in enumerate(v):
        try:
            out.append(_point(p))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"[{k}] {exc}") from None
    return out


def _check_run(run: RunConfig, source: str) -> None:
    if run.mode not in ("lockstep", "realtime"):
        raise ScenarioError(f"{source}: run.mode: must be 'lockstep' or 'realtime', "
                            f"got {run.mode!r}")
    for key in ("dt", "duration"):
        v = getattr(run, key)
        if not (math.isfinite(v) and v > 0):
            raise ScenarioError(f"{source}: run.{key}: must be > 0, got {v!r}")
    if run.dt > run.duration:
        raise ScenarioError(f"{source}: run.dt: must not exceed run.duration ({run.duration})")
    if run.duration / run.dt > MAX_TICKS:
        raise ScenarioError(f"{source}: run.duration: {run.duration:g} s at dt {run.dt:g} s is "
                            f"{run.duration / run.dt:.3g} ticks, more than {MAX_TICKS:.0e}")
    for key in ("max_speed", "max_turn_rate"):
        v = getattr(run, key)
        if not (math.isfinite(v) and v >= 0):
            raise ScenarioError(f"{source}: run.{key}: must be >= 0, got {v!r}")


def _graph(t: _Table, n: int, rng: np.random.Generator) -> IntArray:
    if t.has("edges") == t.has("kind"):
        raise t.fail("edges", "give exactly one of graph.edges or graph.kind")
    if t.has("edges"):
        raw = t.get("edges", lambda v: v)
        if not isinstance(raw, list):
            raise t.fail("edges", "must be a list of [i, j] pairs")
        pairs = []
        seen: dict[tuple[int, int], int] = {}
        for k, e in enumerate(raw):
            where = f"edges[{k}]"
            if (not isinstance(e, list) or len(e) != 2
                    or not all(isinstance(x, int) and not isinstance(x, bool) for x in e)):
                raise t.fail(where, f"must be a pair of agent ids [i, j], got {e!r}")
            i, j = e
            if not (0 <= i < n and 0 <= j < n):
                raise t.fail(where, f"links agent {i if not 0 <= i < n else j}, "
                                    f"which does not exist (ids are 0..{n - 1})")
            if i == j:
                raise t.fail(where, f"links agent {i} to itself")
            link = (min(i, j), max(i, j))          # undirected: [1, 0] is the link [0, 1]
            if link in seen:
                raise t.fail(where, f"repeats the link of graph.edges[{seen[link]}]")
            seen[link] = k
            pairs.append((i, j))
        t.done()
        return graph.normalize(pairs)
    kind = t.get("kind", _choice("path", "ring", "star", "complete", "random"))
    if kind == "random":
        p = t.get("p", _positive, 0.5)
        if p > 1:
            raise t.fail("p", f"must be <= 1, got {p}")
        connected = t.get("connected", _bool, True)
        t.done()
        try:
            return graph.random_graph(n, p, rng, connected=connected)
        except ValueError as exc:
            raise t.fail("p", str(exc)) from None
    if kind == "star":
        centre = t.get("centre", _int, 0)
        if not 0 <= centre < n:
            raise t.fail("centre", f"agent {centre} does not exist (ids are 0..{n - 1})")
        t.done()
        return graph.star(n, centre)
    t.done()
    return {"path": graph.path, "ring": graph.ring, "complete": graph.complete}[kind](n)


def _agents(t: _Table, rng: np.random.Generator) -> FloatArray:
    if t.has("positions") == t.has("count"):
        raise t.fail("positions", "give exactly one of agents.positions or agents.count")
    if t.has("positions"):
        pts = t.get("positions", _points)
        if len(pts) < 2:
            raise t.fail("positions", f"needs at least 2 agents, got {len(pts)}")
        return np.asarray(pts, dtype=np.float64)
    count = t.get("count", _int)
    if count < 2:
        raise t.fail("count", f"needs at least 2 agents, got {count}")
    r = t.table("random", required=True)
    assert r is not None
    box = r.get("box", _point)
    if box[0] >= box[1]:
        raise r.fail("box", f"must be [low, high] with low < high, got {list(box)}")
    sep = r.get("min_separation", _positive)
    r.done()
    placed = place_apart(count, box, sep, rng)
    if placed is None:
        raise r.fail("min_separation", f"cannot place {count} agents {sep} m apart in box "
                                       f"{list(box)}")
    return placed


def place_apart(count: int, box: tuple[float, float], sep: float,
                rng: np.random.Generator) -> FloatArray | None:
    """``count`` points uniform in the square ``box`` [low, high]², each at least ``sep`` [m]
    from those before it (rejection sampling, at most 200 candidates a point), or None.

    A candidate is checked against the points in its 3 × 3 cells of a grid of side ``sep``
    only (O(1) expected, O(count) in all): the same decisions, with the same arithmetic, as
    checking every point placed, so a seed gives the positions it always gave.
    """
    cell = sep * (1.0 + 1e-9)          # a hair over sep: rounding in p / cell cannot hide one
    grid: dict[tuple[int, int], list[npt.NDArray[np.float64]]] = {}
    placed: list[npt.NDArray[np.float64]] = []
    for _ in range(200 * count):
        p = rng.uniform(box[0], box[1], size=2)
        cx, cy = int(np.floor(p[0] / cell)), int(np.floor(p[1] / cell))
        near = (o for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                for o in grid.get((cx + dx, cy + dy), ()))
        if all(np.hypot(*(p - o)) >= sep for o in near):
            placed.append(p)
            grid.setdefault((cx, cy), []).append(p)
            if len(placed) == count:
                return np.asarray(placed)
    return None


def _potential(t: _Table) -> Potential:
    kind = t.get("kind", _choice("log_barrier", "paper"))
    d = t.get("d", _positive)
    if kind == "log_barrier":
        if t.has("h"):
            raise t.fail("h", "only for kind = 'paper' (log_barrier uses k)")
        gain = t.get("k", _positive)
    else:
        if t.has("k"):
            raise t.fail("k", "only for kind = 'log_barrier' (paper uses h)")
        gain = t.get("h", _positive, 1.0)
    t.done()
    return Potential(kind, d, gain)


def _leader(t: _Table, n: int) -> Leader:
    agent_id = t.get("id", _int)
    if not 0 <= agent_id < n:
        raise t.fail("id", f"agent {agent_id} does not exist (ids are 0..{n - 1})")
    mode = t.get("mode", _choice("goal", "stationary"), "goal")
    goal = t.get("goal", _point, None)
    waypoints = tuple(t.get("waypoints", _points, []))
    if goal is not None and waypoints:
        raise t.fail("waypoints", "give leader.goal or leader.waypoints, not both")
    if waypoints == () and t.has("waypoints"):
        raise t.fail("waypoints", "must list at least one [x, y]")
    if mode == "goal" and goal is None and not waypoints:
        raise t.fail("goal", "missing (or give leader.waypoints, or mode = 'stationary')")
    if mode == "stationary" and (goal is not None or waypoints):
        raise t.fail("mode", "a stationary leader has no goal or waypoints")
    avoid = t.get("avoid", _bool, False)
    if mode == "stationary" and avoid:
        raise t.fail("avoid", "a stationary leader does not move (u = 0), so it cannot avoid")
    leader = Leader(agent_id, goal, t.get("epsilon", _positive, 0.01), waypoints, mode, avoid)
    t.done()
    return leader


def _namespace_and_kinematics(top: _Table) -> tuple[str, Any]:
    namespace = top.get("namespace", _str, "zswarm")
    if not _NAMESPACE.fullmatch(namespace):  # match() with $ accepts a trailing newline
        raise top.fail("namespace", f"must be key chunks of letters, digits, '_' or '-', "
                                    f"separated by '/', got {namespace!r}")
    kinematics = top.get("kinematics", _choice("single_integrator", "unicycle"),
                         "single_integrator")
    return namespace, kinematics


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """A :class:`Scenario` from parsed TOML.

    Raises:
        ScenarioError: naming the first bad or unknown field.
    """
    top = _Table(data, "", source)
    name = top.get("name", _str)
    namespace, kinematics = _namespace_and_kinematics(top)
    seed = top.get("seed", _int, 0)
    if seed < 0:  # numpy's default_rng raises a bare ValueError on it
        raise top.fail("seed", f"must be >= 0, got {seed}")
    rng = np.random.default_rng(seed)

    agents_t = top.table("agents", required=True)
    assert agents_t is not None
    positions = _agents(agents_t, rng)
    n = len(positions)
    headings_raw = agents_t.get("headings", lambda v: v, None)
    agents_t.done()
    if headings_raw is None:
        headings = np.zeros(n)
    else:
        if not isinstance(headings_raw, list) or len(headings_raw) != n:
            raise agents_t.fail("headings", f"must be a list of {n} angles [rad]")
        try:
            headings = np.asarray([_real(h) for h in headings_raw])
        except (TypeError, ValueError) as exc:
            raise agents_t.fail("headings", str(exc)) from None

    graph_t = top.table("graph", required=True)
    assert graph_t is not None
    edges = _graph(graph_t, n, rng)

    potential_t = top.table("potential", required=True)
    assert potential_t is not None
    potential = _potential(potential_t)

    leader_t = top.table("leader")
    leader = _leader(leader_t, n) if leader_t is not None else None

    run = _run_table(top.table("run"))
    _check_run(run, source)

    checks_t = top.table("checks")
    checks = Checks()
    if checks_t is not None:
        checks = Checks(
            min_distance=checks_t.get("min_distance", _nonneg, checks.min_distance),
            converged_speed=checks_t.get("converged_speed", _positive, checks.converged_speed),
        )
        checks_t.done()
    top.done()

    closest = _closest_pair(positions, checks.min_distance)
    if closest is not None:
        i, j, dist = closest
        raise ScenarioError(
            f"{source}: agents.positions: agents {i} and {j} collide at the "
            f"start ({dist:.3g} m apart, checks.min_distance = {checks.min_distance})")

    return Scenario(name=name, positions=positions, headings=headings, edges=edges,
                    potential=potential, namespace=namespace, kinematics=kinematics, seed=seed,
                    leader=leader, run=run, checks=checks, source=source)


def _closest_pair(q: FloatArray, limit: float) -> tuple[int, int, float] | None:
    """The closest pair (i < j, distance [m]) if it is no farther apart than ``limit``,
    else None; one search of the pairs within ``limit`` (swarm.pairs), for 10⁵ agents too."""
    if len(q) < 2:
        return None
    if limit > 0:
        i, j, beta = pairs.close_pairs(q, limit)
        if not len(beta):
            return None
        k = int(np.argmin(beta))                    # the first of equals: lowest (i, j)
        return int(i[k]), int(j[k]), float(np.sqrt(beta[k]))
    # limit 0: coincident rows, sorted together (stably: ascending ids within a group, so the
    # lowest pair of each group is adjacent there)
    order = np.lexsort((q[:, 1], q[:, 0]))
    same = np.flatnonzero((np.diff(q[order], axis=0) == 0).all(axis=1))
    if not len(same):
        return None
    a, b = min((int(order[k]), int(order[k + 1])) for k in same)
    return a, b, 0.0


def _run_table(run_t: _Table | None) -> RunConfig:
    run = RunConfig()
    if run_t is None:
        return run
    run = RunConfig(
        mode=run_t.get("mode", _choice("lockstep", "realtime"), run.mode),
        dt=run_t.get("dt", _positive, run.dt),
        duration=run_t.get("duration", _positive, run.duration),
        max_speed=run_t.get("max_speed", _nonneg, run.max_speed),
        max_turn_rate=run_t.get("max_turn_rate", _nonneg, run.max_turn_rate),
    )
    run_t.done()
    return run


def parse_agent_config(data: Mapping[str, Any], source: str = "<agent config>") -> AgentConfig:
    """An :class:`AgentConfig` from parsed TOML, validated as strictly as a scenario.

    Raises:
        ScenarioError: naming the first bad or unknown field.
    """
    top = _Table(data, "", source)
    agent_id = top.get("agent_id", _int)
    if agent_id < 0:
        raise top.fail("agent_id", f"must be >= 0, got {agent_id}")
    namespace, kinematics = _namespace_and_kinematics(top)

    def ids(v: Any) -> tuple[int, ...]:
        if not isinstance(v, list):
            raise TypeError("must be a list of agent ids")
        out = tuple(_int(x) for x in v)
        if any(x < 0 or x == agent_id for x in out) or len(set(out)) != len(out):
            raise ValueError(f"must be distinct ids >= 0 other than {agent_id}, got {v!r}")
        return tuple(sorted(out))

    neighbours = top.get("neighbours", ids)
    pot_t = top.table("potential", required=True)
    assert pot_t is not None
    potential = _potential(pot_t)
    run = _run_table(top.table("run"))
    _check_run(run, source)
    top.done()
    return AgentConfig(agent_id, neighbours, potential, namespace, kinematics, run, source)


def load_agent_config(path: str | Path) -> AgentConfig:
    """Read and validate an agent config file.

    Raises:
        ScenarioError: unreadable file, bad TOML, or a bad field.
    """
    return parse_agent_config(_read_toml(path), str(path))


def _read_toml(path: str | Path) -> dict[str, Any]:
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{source}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Raises:
        ScenarioError: unreadable file, bad TOML, or a bad field.
    """
    return parse_scenario(_read_toml(path), str(path))
