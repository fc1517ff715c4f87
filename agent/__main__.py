"""``python -m agent SCENARIO --id I --connect ENDPOINT``: one robot's controller, law (5).

Or, on a robot that should know only its own part: ``python -m agent --config agent-I.toml
--connect ENDPOINT`` with a file from ``zswarm scenario agent-config SCENARIO --id I``.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from agent.node import AgentNode
from swarm.errors import ScenarioError
from swarm.process import add_process_args, run_process, with_overrides
from swarm.scenario import AgentConfig, load_agent_config, load_scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zswarm agent", description="Run one agent (law (5)).")
    add_process_args(p, scenario_optional=True)
    p.add_argument(
        "--id",
        dest="agent_id",
        type=int,
        default=None,
        help="this agent's id (required with a scenario)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="an agent config (zswarm scenario agent-config) instead of a scenario",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=0.5,
        metavar="S",
        help="realtime: odometry older than S seconds makes the command zero",
    )
    return p


def load(args: argparse.Namespace) -> AgentConfig:
    """This agent's config, from ``--config`` or from the scenario and ``--id``.

    Raises:
        ScenarioError: a bad file, a missing id, or an id that disagrees.
    """
    if (args.config is None) == (args.scenario is None):
        raise ScenarioError("give a scenario file with --id, or --config FILE (not both)")
    if args.config is not None:
        config = load_agent_config(args.config)
        if args.agent_id is not None and args.agent_id != config.agent_id:
            raise ScenarioError(
                f"{args.config}: agent_id: is {config.agent_id}, but --id {args.agent_id}"
            )
    else:
        if args.agent_id is None:
            raise ScenarioError(f"{args.scenario}: --id: required with a scenario")
        config = load_scenario(args.scenario).member(args.agent_id)
    return with_overrides(config, args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def make(config: AgentConfig, session: zenoh.Session) -> AgentNode:
        return AgentNode(config, session, config.run.mode, stale_s=args.stale)

    who = f"agent {args.agent_id if args.agent_id is not None else ''}".strip()
    return run_process(args, who, make, lambda node, parent: node.run(parent=parent), load)


if __name__ == "__main__":
    sys.exit(main())
