"""Benchmark: the whole ``armreg demo`` session, its speed, its memory and where its time goes.

Runs the demo (identify, design with step tests, teach, the five playbacks) on the embedded
simulator in a child process and reports simulated seconds per wall second (the demo's own
``sim_seconds / wall_seconds``), the child's CPU time and peak RSS. With ``--profile`` it runs
the demo again under cProfile and shares the CPU time out by what spends it: the drives and
the arm, MuJoCo, the CAN codec, the session log, the host.

Usage: ``python tools/bench_session.py [--steps 10,30,50] [--profile] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

#: Where CPU time is spent, by the file a function lives in: first match wins.
AREAS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("session log (MCAP, JSON)", ("mcap_log.py", "session_log.py", "/mcap/", "/json/",
                                  "zstandard", "lz4", "orjson")),
    ("CAN codec", ("dbc/protocol.py", "/cantools/")),
    ("MuJoCo", ("mujoco", "mj_")),
    ("drives and arm", ("firmware_sim/",)),
    ("python-can", ("/can/",)),
    ("host", ("armreg_embedded/", "dbc/")),
)


def run_demo(arguments: list[str]) -> dict[str, float]:
    """Run ``armreg demo`` in a child process; return its speed, CPU time and peak RSS."""
    with tempfile.TemporaryDirectory() as folder:
        result = Path(folder) / "demo.json"
        started = time.perf_counter()
        child = subprocess.Popen(
            [sys.executable, "-m", "armreg_embedded", "demo", "--log-dir", folder,
             "--json", str(result), *arguments], stdout=subprocess.DEVNULL)
        _, status, usage = os.wait4(child.pid, 0)
        wall = time.perf_counter() - started
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"error: armreg demo failed (exit {status})")
        demo = json.loads(result.read_text(encoding="utf-8"))
        log_bytes = sum(p.stat().st_size for p in Path(folder).glob("*.mcap"))
    return {
        "sim_seconds": demo["sim_seconds"],
        "wall_seconds": demo["wall_seconds"],
        "sim_seconds_per_wall_second": demo["sim_seconds"] / demo["wall_seconds"],
        "process_wall_seconds": wall,
        "cpu_seconds": usage.ru_utime + usage.ru_stime,
        "peak_rss_mb": usage.ru_maxrss / 1024.0,
        "log_mb": log_bytes / 1e6,
    }


def area_of(filename: str, function: str) -> str:
    """Return the area a function belongs to, by its file (a built-in: by its name)."""
    where = function if filename == "~" else filename  # cProfile's file of a built-in
    for area, markers in AREAS:
        if any(marker in where for marker in markers):
            return area
    return "other (numpy, scipy, interpreter)"


def profile_demo(arguments: list[str]) -> dict[str, float]:
    """Run the demo in this process under cProfile; return the share of CPU time per area, %."""
    from armreg_embedded import cli

    with tempfile.TemporaryDirectory() as folder:
        profiler = cProfile.Profile()
        profiler.runcall(cli.main, ["demo", "--log-dir", folder, *arguments])
    stats: dict[Any, Any] = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
    spent: dict[str, float] = {}
    for (filename, _, function), (_, _, own, _, _) in stats.items():
        area = area_of(filename, function)
        spent[area] = spent.get(area, 0.0) + own
    total = sum(spent.values())
    return {area: 100.0 * seconds / total
            for area, seconds in sorted(spent.items(), key=lambda item: -item[1])}


def main() -> None:
    """Print the benchmark's figures (and write them as JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", help="identification steps, deg (default: the paper's plan)")
    parser.add_argument("--profile", action="store_true",
                        help="also share the CPU time out by area (a second, slower run)")
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    args = parser.parse_args()
    arguments = ["--steps", args.steps] if args.steps else []
    figures: dict[str, Any] = run_demo(arguments)
    print(f"armreg demo: {figures['sim_seconds']:.1f} s simulated in "
          f"{figures['wall_seconds']:.1f} s wall: "
          f"{figures['sim_seconds_per_wall_second']:.1f} x real time")
    print(f"process: {figures['process_wall_seconds']:.1f} s wall, "
          f"{figures['cpu_seconds']:.1f} s CPU, peak RSS {figures['peak_rss_mb']:.0f} MB, "
          f"session log {figures['log_mb']:.1f} MB")
    if args.profile:
        figures["cpu_share_pct"] = profile_demo(arguments)
        print("CPU time by area (cProfile, own time):")
        for area, share in figures["cpu_share_pct"].items():
            print(f"  {share:5.1f} %  {area}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2), encoding="utf-8")


if __name__ == "__main__":
    main()
