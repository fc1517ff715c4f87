"""``python -m leader SCENARIO --connect ENDPOINT``: the leader (law (11))."""

from __future__ import annotations

import argparse
import sys

import zenoh

from leader.node import LeaderNode
from swarm.errors import ScenarioError, UsageError
from swarm.process import add_process_args, run_process, scenario_from_args
from swarm.scenario import Scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="zswarm leader", description="Run the leader: the member that knows the goal."
    )
    add_process_args(p)
    p.add_argument(
        "--id",
        dest="agent_id",
        type=int,
        default=None,
        help="the leader's id (must match the scenario's [leader] id)",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=0.5,
        metavar="S",
        help="realtime: odometry older than S seconds makes the command zero",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def load(args: argparse.Namespace) -> Scenario:
        """The scenario, refused before any session opens unless it has this leader."""
        scenario = scenario_from_args(args)
        if scenario.leader is None:
            raise ScenarioError(f"leader: {scenario.source}: no [leader] table")
        if args.agent_id is not None and args.agent_id != scenario.leader.agent_id:
            raise UsageError(
                f"leader: --id {args.agent_id}: the scenario's leader is "
                f"agent {scenario.leader.agent_id}"
            )
        return scenario

    def make(scenario: Scenario, session: zenoh.Session) -> LeaderNode:
        return LeaderNode(scenario, session, scenario.run.mode, stale_s=args.stale)

    return run_process(args, "leader", make, lambda node, parent: node.run(parent=parent), load)


if __name__ == "__main__":
    sys.exit(main())
