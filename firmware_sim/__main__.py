"""``python -m firmware_sim``: the three simulated drives in real time on a python-can bus."""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable
from pathlib import Path

import can

from firmware_sim.hand import HandRoute
from firmware_sim.plant import load_plant
from firmware_sim.rack import DriveRack
from firmware_sim.realtime import run_realtime


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m firmware_sim",
        description="Run the simulated drives of the armreg arm in real time on a CAN bus.")
    parser.add_argument("--interface", help="python-can interface, e.g. socketcan, udp_multicast")
    parser.add_argument("--channel", help="python-can channel, e.g. vcan0 or 239.0.0.1")
    parser.add_argument("--bitrate", type=int, help="bitrate, bit/s")
    parser.add_argument("--plant", type=Path, help="plant file (TOML); the paper's arm if omitted")
    parser.add_argument("--hand", type=Path, help="hand route (CSV t,j1,j2,j3) for lead-through")
    parser.add_argument("--log", type=Path, help="write the ground truth to this MCAP file")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")
    parser.add_argument("--unplug-on-signal", type=int, metavar="NODE",
                        help="fault injection: SIGUSR1 unplugs this drive (bus and power), "
                             "SIGUSR2 plugs it back (it powers up afresh)")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    return parser


def _plugging_on_signals(rack: DriveRack, node: int | None) -> Callable[[], bool]:
    """Unplug ``node`` on SIGUSR1 and plug it back on SIGUSR2; return what applies them.

    The signal only records the wish; the returned callable, run between frames, carries it
    out, so no drive changes in the middle of a tick. It always returns True.
    """
    wished: list[bool] = []
    if node is not None:
        if node not in [d.node_id for d in rack.drives]:
            raise ValueError(f"--unplug-on-signal: no drive {node} in the plant")
        signal.signal(signal.SIGUSR1, lambda signum, frame: wished.append(False))
        signal.signal(signal.SIGUSR2, lambda signum, frame: wished.append(True))

    def apply() -> bool:
        while wished:
            (rack.plug if wished.pop(0) else rack.unplug)(node or 0)
        return True

    return apply


def main(argv: list[str] | None = None) -> int:
    """Run the simulator; return the exit code."""
    args = _parser().parse_args(argv)
    stop = {"requested": False}

    def request_stop(signum: int, frame: object) -> None:
        stop["requested"] = True

    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGINT, request_stop)
    try:
        plant = load_plant(args.plant)
        route = HandRoute.from_csv(args.hand) if args.hand else None
        config = {k: v for k, v in (("interface", args.interface), ("channel", args.channel),
                                    ("bitrate", args.bitrate)) if v is not None}
        rack = DriveRack(plant, route)
        plugging = _plugging_on_signals(rack, args.unplug_on_signal)
        with can.Bus(**config) as bus:
            run_realtime(rack, bus, args.duration, args.log,
                         keep_running=lambda: plugging() and not stop["requested"])
    except Exception as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
