"""Benchmark: simulated seconds per wall second of the embedded arm at the default rates.

The three drives run their 1 kHz loops and send feedback and status at the DBC rates; a
host streams set-points to all three at the SETPOINT cycle time, sends its heartbeat and
checks every frame it receives, so the figure is what a virtual-time session gets.

Usage: ``python tools/bench_sim.py [--seconds S] [--plant FILE] [--json]``; ``--plant``
defaults to the paper's arm on MuJoCo (``--plant firmware_sim/arms/paper_joints.toml`` for the
ideal joints).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

from dbc import protocol, timing
from dbc.protocol import DriveCommand, DriveMode, Frame, FrameBuilder, FrameChecker
from firmware_sim.embedded import EmbeddedSimulator
from firmware_sim.plant import load_plant


def run(sim_seconds: float, plant_file: Path | None = None) -> dict[str, float]:
    """Run the benchmark for ``sim_seconds`` of virtual time; return its figures."""
    plant = load_plant(plant_file)
    nodes = [j.node_id for j in plant.joints]
    period = timing.period("SETPOINT", nodes[0])
    heartbeat = timing.period("HOST_HEARTBEAT")
    with EmbeddedSimulator(plant) as sim:
        builder = FrameBuilder(owner=1)
        checker = FrameChecker(protocol.frame_ids(nodes, [f"DRIVE{n}" for n in nodes]))
        bus = sim.host_bus
        bus.send(builder.build("HOST_HEARTBEAT", None, 0.0, host_state=0, owner=1))
        for node in nodes:
            bus.send(builder.build("PARAM_REQUEST", node, param_id=1, operation=2, value=2.0))
            bus.send(builder.build("COMMAND", node, command=DriveCommand.SHUTDOWN, mode=0))
            bus.send(builder.build("COMMAND", node, command=DriveCommand.ENABLE,
                                   mode=DriveMode.POSITION))
        received = 0
        steps = round(sim_seconds / period)
        beat_every = max(1, round(heartbeat / period))
        start = time.perf_counter()
        for k in range(steps):
            t = k * period
            if k % beat_every == 0:
                bus.send(builder.build("HOST_HEARTBEAT", None, t, host_state=0, owner=1))
            for node in nodes:
                angle = 20.0 * math.sin(2 * math.pi * 0.5 * t)
                speed = 20.0 * math.pi * math.cos(2 * math.pi * 0.5 * t)
                bus.send(builder.build("SETPOINT", node, t, position=angle, velocity=speed,
                                       voltage=0.0))
            sim.advance_to(t + period)
            while (msg := bus.recv(0.0)) is not None:
                received += isinstance(checker.check(msg), Frame)
        wall = time.perf_counter() - start
        return {
            "sim_seconds": steps * period,
            "wall_seconds": wall,
            "sim_seconds_per_wall_second": steps * period / wall,
            "frames_on_bus": float(sim.network.frames),
            "frames_received_by_host": float(received),
            "bus_load_pct": 100.0 * sim.network.busy_time / sim.now,
        }


def main() -> None:
    """Print the benchmark's figures (or JSON with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="virtual seconds to run")
    parser.add_argument("--plant", type=Path, help="plant file (default: the paper's arm)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    args = parser.parse_args()
    figures = run(args.seconds, args.plant)
    if args.json:
        print(json.dumps(figures, indent=2))
        return
    print(f"simulated {figures['sim_seconds']:.1f} s in {figures['wall_seconds']:.2f} s wall: "
          f"{figures['sim_seconds_per_wall_second']:.2f} simulated s per wall s")
    print(f"bus: {figures['frames_on_bus']:.0f} frames, measured load "
          f"{figures['bus_load_pct']:.1f} % (worst-case stuffing)")


if __name__ == "__main__":
    main()
