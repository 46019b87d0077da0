"""Benchmark: simulated seconds per wall second of the embedded arm at the default rates.

The three drives run their 1 kHz loops and send feedback and status at the DBC rates; a
host streams set-points to all three at the SETPOINT cycle time, sends its heartbeat and
checks every frame it receives, so the figure is what a virtual-time session gets. Then
two floors under whatever the drives, the bus and the host are made to cost: the arm alone,
its physics stepped one drive tick at a time with nothing else; and the bus's frames alone,
each built and checked once again by the codec with nothing around it.

Usage: ``python tools/bench_sim.py [--seconds S] [--plant FILE] [--json]``; ``--plant``
defaults to the paper's arm on MuJoCo (``--plant firmware_sim/arms/paper_joints.toml`` for the
ideal joints).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import can
import mujoco

from dbc import protocol, timing
from dbc.protocol import DriveCommand, DriveMode, Frame, FrameBuilder, FrameChecker
from firmware_sim.arm import Arm, MujocoArm, physics_substeps
from firmware_sim.embedded import EmbeddedSimulator
from firmware_sim.plant import load_plant

#: The benchmark host's owner id (its HOST_HEARTBEAT.owner), in its owner-protected CRCs.
HOST_OWNER = 1


def run(sim_seconds: float, plant_file: Path | None = None) -> dict[str, float]:
    """Run the benchmark for ``sim_seconds`` of virtual time; return its figures."""
    plant = load_plant(plant_file)
    nodes = [j.node_id for j in plant.joints]
    period = timing.period("SETPOINT", nodes[0])
    heartbeat = timing.period("HOST_HEARTBEAT")
    with EmbeddedSimulator(plant) as sim:
        builder = FrameBuilder(owner=HOST_OWNER)
        checker = FrameChecker(protocol.frame_ids(nodes, [f"DRIVE{n}" for n in nodes]))
        carried: list[can.Message] = []  # every frame on the bus, for frames_alone

        def send(msg: can.Message) -> None:
            carried.append(msg)
            sim.host_bus.send(msg)

        send(builder.build("HOST_HEARTBEAT", None, 0.0, host_state=0, owner=HOST_OWNER))
        for node in nodes:
            send(builder.build("PARAM_REQUEST", node, param_id=1, operation=2, value=2.0))
            send(builder.build("COMMAND", node, command=DriveCommand.SHUTDOWN, mode=0))
            send(builder.build("COMMAND", node, command=DriveCommand.ENABLE,
                               mode=DriveMode.POSITION))
        received = 0
        steps = round(sim_seconds / period)
        beat_every = max(1, round(heartbeat / period))
        start = time.perf_counter()
        for k in range(steps):
            t = k * period
            if k % beat_every == 0:
                send(builder.build("HOST_HEARTBEAT", None, t, host_state=0, owner=HOST_OWNER))
            for node in nodes:
                angle = 20.0 * math.sin(2 * math.pi * 0.5 * t)
                speed = 20.0 * math.pi * math.cos(2 * math.pi * 0.5 * t)
                send(builder.build("SETPOINT", node, t, position=angle, velocity=speed,
                                   voltage=0.0))
            sim.advance_to(t + period)
            while (msg := sim.host_bus.recv(0.0)) is not None:
                carried.append(msg)
                received += isinstance(checker.check(msg), Frame)
        wall = time.perf_counter() - start
        arm = arm_alone(sim.rack.arm, sim.rack.drives[0].loop_period, round(sim_seconds * 50))
        return {
            **arm,
            "frames_codec_us_per_sim_ms": frames_alone(carried, steps * period),
            "sim_seconds": steps * period,
            "wall_seconds": wall,
            "sim_seconds_per_wall_second": steps * period / wall,
            "frames_on_bus": float(sim.network.frames),
            "frames_received_by_host": float(received),
            "bus_load_pct": 100.0 * sim.network.busy_time / sim.now,
        }


def best_seconds(run: Callable[[], object], runs: int) -> float:
    """Return the shortest wall time of ``runs`` calls of ``run``, s."""
    best = math.inf
    for _ in range(runs):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def frames_alone(carried: list[can.Message], sim_seconds: float) -> float:
    """Build and check again, alone, every frame the bus carried; return µs per simulated ms.

    The codec's part of the floor: on the bus each frame is built once by its sender and
    checked once by its receiver. Here one builder makes each again from its decoded signals
    and one checker listening to every ID checks each original; each the best of three runs.
    """
    every_id = frozenset(m.frame_id for m in protocol.database().messages)
    decoded = [FrameChecker(every_id, owner=HOST_OWNER).check(msg) for msg in carried]
    builds = [(f.kind, f.node_id, f.timestamp,
               {k: v for k, v in f.signals.items() if k not in ("counter", "crc")})
              for f in decoded if isinstance(f, Frame)]
    if len(builds) != len(carried):
        raise SystemExit("error: a frame the bus carried does not check again")

    def build_all() -> None:
        builder = FrameBuilder(owner=HOST_OWNER)
        for kind, node, t, signals in builds:
            builder.build(kind, node, t, **signals)

    def check_all() -> None:
        checker = FrameChecker(every_id, owner=HOST_OWNER)
        for msg in carried:
            checker.check(msg)

    spent = best_seconds(build_all, 3) + best_seconds(check_all, 3)
    return spent / (sim_seconds * 1e3) * 1e6


def arm_alone(arm: Arm, tick: float, ticks: int) -> dict[str, float]:
    """Step the arm alone, one drive tick at a time, as the rack does; return µs per sim ms.

    The floor under any speed-up of the rest: the physics with no drive, bus or host around
    it, through ``Arm.step`` and, for the MuJoCo arm, MuJoCo's own ``mj_step`` on a copy of
    its state with the same inputs written into it. The motors get 2 V sines (0.5–1.5 Hz):
    the joints swing a few degrees, through their friction, never onto a stop (a joint held
    on a stop would time the stop's constraint instead). Each the best of five runs.
    """
    volts = [[2.0 * math.sin(2.0 * math.pi * (0.5 + 0.5 * j) * k * tick + j)
              for j in range(len(arm.joints))] for k in range(ticks)]
    pushes = [0.0] * len(arm.joints)

    def best_us(run: Callable[[], object]) -> float:
        return best_seconds(run, 5) / (ticks * tick * 1e3) * 1e6

    def through_the_arm() -> None:
        for u in volts:
            arm.step(u, tick, pushes)

    figures = {"arm_alone_us_per_sim_ms": best_us(through_the_arm)}
    if isinstance(arm, MujocoArm):
        # The arm's steps above set its model's timestep for this tick.
        substeps = physics_substeps(tick)
        model, data = arm.model, copy.copy(arm.data)
        ctrl = data.ctrl

        def mujoco_alone() -> None:
            for u in volts:
                ctrl[:] = u
                mujoco.mj_step(model, data, substeps)

        figures["mj_step_us_per_sim_ms"] = best_us(mujoco_alone)
    return figures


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
    mujoco_share = (f", of which MuJoCo's own mj_step {figures['mj_step_us_per_sim_ms']:.1f} µs"
                    if "mj_step_us_per_sim_ms" in figures else "")
    print(f"the arm alone (physics only, one drive tick per step): "
          f"{figures['arm_alone_us_per_sim_ms']:.1f} µs per simulated ms{mujoco_share} "
          f"(50× real time allows 20 µs for everything)")
    print(f"the bus's frames alone (each built and checked once again): "
          f"{figures['frames_codec_us_per_sim_ms']:.1f} µs per simulated ms")


if __name__ == "__main__":
    main()
