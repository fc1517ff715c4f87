"""``python -m agent SCENARIO --id I --connect ENDPOINT``: one robot's controller."""

from __future__ import annotations

import argparse
import sys

import zenoh

from agent.node import AgentNode
from swarm.process import add_process_args, run_process
from swarm.scenario import Scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zswarm agent", description="Run one agent (law (5)).")
    add_process_args(p)
    p.add_argument("--id", dest="agent_id", type=int, required=True, help="this agent's id")
    p.add_argument("--stale", type=float, default=0.5, metavar="S",
                   help="realtime: odometry older than S seconds makes the command zero")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def make(scenario: Scenario, session: zenoh.Session) -> AgentNode:
        if not 0 <= args.agent_id < scenario.n:
            raise NotImplementedError(f"--id {args.agent_id}: the scenario has agents "
                                      f"0..{scenario.n - 1}")
        return AgentNode(scenario, args.agent_id, session, scenario.run.mode,
                         stale_s=args.stale)

    return run_process(args, f"agent {args.agent_id}", make,
                       lambda node, parent: node.run(parent=parent))


if __name__ == "__main__":
    sys.exit(main())
