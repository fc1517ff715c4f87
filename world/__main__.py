"""``python -m world SCENARIO --connect ENDPOINT``: the simulated world."""

from __future__ import annotations

import argparse
import sys

from swarm.process import add_process_args, run_process
from world.node import WorldNode


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zswarm world", description="Run the simulated world.")
    add_process_args(p)
    p.add_argument("--sense", choices=["odom", "query"], default="odom",
                   help="odom: carry each robot's scan in its odometry (fast; the sense "
                        "queryable is served too); query: agents must ask {ns}/sense/{i}")
    p.add_argument("--no-observer", action="store_true",
                   help="do not wait for an observer before starting")
    p.add_argument("--cmd-timeout", type=float, default=None, metavar="S",
                   help="realtime watchdog: a command older than S seconds stops the robot "
                        "(default 5 dt)")
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S",
                   help="give up if the start barrier is not met within S seconds")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_process(
        args, "world",
        lambda scenario, session: WorldNode(
            scenario, session, scenario.run.mode, scan_in_odom=args.sense == "odom",
            expect_observer=not args.no_observer, cmd_timeout_s=args.cmd_timeout),
        lambda node, parent: node.run(start_timeout_s=args.start_timeout, parent=parent))


if __name__ == "__main__":
    sys.exit(main())
