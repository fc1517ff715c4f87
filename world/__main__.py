"""``python -m world SCENARIO --connect ENDPOINT``: the simulated world."""

from __future__ import annotations

import argparse
import sys

from world.serve import add_world_args, serve_world


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zswarm world", description="Run the simulated world.")
    add_world_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return serve_world(build_parser().parse_args(argv), "world")


if __name__ == "__main__":
    sys.exit(main())
