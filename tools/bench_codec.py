"""Benchmark: frames built and checked per second by our codec against plain cantools.

For SETPOINT, FEEDBACK and STATUS of drive 1: ``FrameBuilder.build`` and
``FrameChecker.check`` (counter, CRC, value checks included) against what a codec written on
cantools alone costs: ``db.encode_message`` with the counter filled in and the CRC-8 from
crccheck, and ``db.decode_message`` after the same CRC check.

Usage: ``python tools/bench_codec.py [--frames N] [--repeat R] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
from crccheck.crc import Crc8SaeJ1850

from dbc import protocol
from dbc.protocol import FrameBuilder, FrameChecker

NODE = 1
SIGNALS: dict[str, dict[str, float]] = {
    "SETPOINT": {"position": 12.345, "velocity": 1.5, "voltage": 0.75},
    "FEEDBACK": {"position": 12.34567, "velocity": 1.5, "voltage": 0.75, "saturated": 0,
                 "at_limit": 0},
    "STATUS": {"power_state": 2, "mode": 1, "fault_code": 0, "rejected_frames": 0,
               "last_reject": 0, "following": 1},
}


def _per_frame(run: Callable[[int], None], frames: int, repeat: int) -> float:
    """Return the median time of one frame, µs, over ``repeat`` runs of ``frames`` frames."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run(frames)
        times.append((time.perf_counter() - start) / frames)
    return 1e6 * statistics.median(times)


def _ours(kind: str) -> tuple[Callable[[int], None], Callable[[int], None]]:
    signals = SIGNALS[kind]
    builder = FrameBuilder()
    fid = protocol.frame_id(kind, NODE)

    def build(n: int) -> None:
        for _ in range(n):
            builder.build(kind, NODE, 0.0, **signals)

    sample = [FrameBuilder().build(kind, NODE, 0.0, **signals) for _ in range(16)]

    def check(n: int) -> None:
        checker = FrameChecker([fid])
        for i in range(n):
            checker.check(sample[i % 16])

    return build, check


def _cantools(kind: str) -> tuple[Callable[[int], None], Callable[[int], None]]:
    db = protocol.database()
    fid = protocol.frame_id(kind, NODE)
    message = db.get_message_by_frame_id(fid)
    names = {s.name for s in message.signals}
    crc_byte = message.get_signal_by_name("crc").start // 8 if "crc" in names else None
    signals: dict[str, Any] = dict(SIGNALS[kind])

    def crc(data: bytes | bytearray) -> int:
        assert crc_byte is not None
        return int(Crc8SaeJ1850.calc(fid.to_bytes(2, "little") + bytes(data[:crc_byte])
                                     + bytes(data[crc_byte + 1:])))

    def build_one(counter: int) -> can.Message:
        values = {**signals, "counter": counter % 16}
        if crc_byte is not None:
            values["crc"] = 0
        data = bytearray(db.encode_message(fid, values))
        if crc_byte is not None:
            data[crc_byte] = crc(data)
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    def build(n: int) -> None:
        for i in range(n):
            build_one(i)

    sample = [build_one(i) for i in range(16)]

    def check(n: int) -> None:
        for i in range(n):
            msg = sample[i % 16]
            if crc_byte is not None and msg.data[crc_byte] != crc(msg.data):
                raise AssertionError("bad CRC")
            db.decode_message(fid, bytes(msg.data), decode_choices=False)

    return build, check


def main() -> None:
    """Print µs per frame and frames per second, ours against cantools."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20000, help="frames per run")
    parser.add_argument("--repeat", type=int, default=5, help="runs; the median is reported")
    parser.add_argument("--json", type=Path, help="also write the figures to this file")
    args = parser.parse_args()
    result: dict[str, dict[str, float]] = {}
    print(f"{'frame':9} {'op':6} {'ours us':>9} {'cantools us':>12} {'ours /s':>10} {'x':>6}")
    for kind in SIGNALS:
        ours, plain = _ours(kind), _cantools(kind)
        for op, mine, theirs in (("build", ours[0], plain[0]), ("check", ours[1], plain[1])):
            us = _per_frame(mine, args.frames, args.repeat)
            ref = _per_frame(theirs, args.frames, args.repeat)
            result[f"{kind}.{op}"] = {"ours_us": us, "cantools_us": ref,
                                      "ours_per_s": 1e6 / us, "cantools_per_s": 1e6 / ref}
            print(f"{kind:9} {op:6} {us:9.2f} {ref:12.2f} {1e6 / us:10.0f} {ref / us:6.1f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
