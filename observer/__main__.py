"""``python -m observer SCENARIO --out DIR --connect ENDPOINT``: record, check, verdict."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# rerun's SDK skips its usage telemetry when CI is set: an observer on a robot network talks
# to its zenoh router and writes files, nothing else. ZSWARM_RERUN_ANALYTICS=1 keeps it.
if os.environ.get("ZSWARM_RERUN_ANALYTICS") != "1":
    os.environ.setdefault("CI", "1")

from observer.journal import JournalError, check_journal, header_of
from observer.node import ObserverNode
from swarm.errors import ScenarioError
from swarm.process import add_process_args, run_process, scenario_from_args
from swarm.scenario import Scenario


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="zswarm observer", description="Record a run, check it, exit with the verdict."
    )
    add_process_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        metavar="S",
        help="give up (and write what it has) after S seconds",
    )
    p.add_argument(
        "--log-every",
        type=int,
        default=0,
        metavar="N",
        help="log every N-th tick to rerun (the .npz keeps all); default: "
        "at most 50 Hz of simulated time",
    )
    p.add_argument(
        "--rerun-serve",
        type=int,
        default=None,
        metavar="PORT",
        help="also serve the recording live to rerun viewers on 127.0.0.1:PORT "
        "(rerun rerun+http://127.0.0.1:PORT/proxy)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="lower this process's CPU priority by N (zswarm run passes 10: the "
        "observer is off the control loop's path, and on a loaded machine it "
        "should yield to the agents, the world and the router)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="go on from OUT/observer.journal (a restarted observer of the same "
        "run; without it the journal is started afresh)",
    )
    return p


def load(args: argparse.Namespace) -> Scenario:
    """The scenario; with ``--resume``, the journal in ``--out`` must be of this run.

    Raises:
        ScenarioError: a bad scenario, or a journal of another run.
    """
    scenario = scenario_from_args(args)
    journal = args.out / "observer.journal"
    if args.resume and journal.exists():
        try:
            check_journal(journal, header_of(scenario))
        except JournalError as exc:
            raise ScenarioError(f"--resume: {exc}") from None
    return scenario


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.nice:
        os.nice(args.nice)
    return run_process(
        args,
        "observer",
        lambda scenario, session: ObserverNode(
            scenario,
            session,
            args.out,
            scenario.run.mode,
            log_every=args.log_every,
            serve_port=args.rerun_serve,
            resume=args.resume,
        ),
        lambda node, parent: node.run(timeout_s=args.timeout, parent=parent),
        load,
    )


if __name__ == "__main__":
    sys.exit(main())
