"""The ``armreg`` command: one entry point, each subcommand in its own module."""

from __future__ import annotations

import argparse
import sys

from armreg_embedded import __version__
from armreg_embedded.subparsers import demo, design, identify, log, playback, teach


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    parser = argparse.ArgumentParser(
        prog="armreg", description="Identify, tune, teach and play back a 3-joint arm over CAN.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    parser.add_argument("--version", action="version", version=f"armreg {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (demo, identify, design, teach, playback, log):
        module.add_subparser(subparsers)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
