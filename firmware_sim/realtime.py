"""The drive rack in real time on any python-can bus, with an optional ground-truth log."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from dbc import protocol
from dbc.mcap_log import McapLog
from firmware_sim.drive import FIRMWARE_VERSION
from firmware_sim.rack import DriveRack, TruthRecorder

#: Ground truth is logged at this period, s.
TRUTH_PERIOD = 0.01

TRUTH_TOPIC = "/sim/truth"
TRUTH_SCHEMA: dict[str, Any] = {
    "title": "armreg.SimTruth",
    "description": "What the simulator knows and the host can only estimate: true joint "
                   "angles, velocities, applied voltages and drive states.",
    "type": "object",
    "properties": {
        "joints": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "node_id": {"type": "integer"},
                    "angle_deg": {"type": "number"},
                    "angle_min_deg": {"type": "number",
                                      "description": "Lowest true angle at the drive's ticks "
                                                     "since the previous sample, and now"},
                    "angle_max_deg": {"type": "number",
                                      "description": "Highest true angle at the drive's "
                                                     "ticks since the previous sample, and "
                                                     "now"},
                    "reference_deg": {"type": ["number", "null"],
                                      "description": "The reference the drive's position law "
                                                     "followed at its last tick (null while "
                                                     "it does not run)"},
                    "velocity_dps": {"type": "number"},
                    "applied_volts": {"type": "number"},
                    "power_state": {"type": "string"},
                    "mode": {"type": "string"},
                    "fault": {"type": "string"},
                    "rejected_frames": {"type": "integer"},
                    "feedback_delay_s": {"type": "number",
                                         "description": "How long after its sample the "
                                                        "drive's FEEDBACK left, its mean over "
                                                        "about the last second"},
                    "plugged": {"type": "boolean",
                                "description": "On the bus and powered (fault injection)"},
                },
                "required": ["node_id", "angle_deg", "angle_min_deg", "angle_max_deg",
                             "reference_deg", "velocity_dps", "applied_volts",
                             "power_state", "mode", "fault", "rejected_frames",
                             "feedback_delay_s", "plugged"],
            },
        },
    },
    "required": ["joints"],
}


def truth_message(rack: DriveRack, since: float, now: float) -> dict[str, Any]:
    """Return the ground truth of every joint as one ``armreg.SimTruth`` message.

    The joints' state is the arm's at its next tick (``rack.next_tick``), which it has been
    moved on to; the rack's truth recorder holds the angles at every tick up to ``now``, s:
    their range since ``since`` and the angle at the next tick go with the sample (a joint
    hunting across an encoder count can cross it and come back between two samples, and a
    host's reading is judged against what the encoder read). ``reference_deg`` is the
    reference each drive's position law followed at its last tick, None while it does not run.
    """
    ranges = []
    for index, joint in enumerate(rack.joints):
        ticks = rack.truth.angle_range(index, since, now) if rack.truth is not None else None
        angle = joint.angle_deg
        ranges.append((angle, angle) if ticks is None
                      else (min(ticks[0], angle), max(ticks[1], angle)))
    return {"joints": [
        {"node_id": drive.node_id, "angle_deg": joint.angle_deg,
         "angle_min_deg": low, "angle_max_deg": high, "reference_deg": drive.reference,
         "velocity_dps": joint.velocity_dps, "applied_volts": joint.applied_volts,
         "power_state": drive.state.name, "mode": drive.mode.name, "fault": drive.fault.name,
         "rejected_frames": drive.rejected_frames, "feedback_delay_s": drive.feedback_delay,
         "plugged": drive.node_id not in rack.unplugged}
        for drive, joint, (low, high) in zip(rack.drives, rack.joints, ranges, strict=True)
    ]}


def run_realtime(rack: DriveRack, bus: can.BusABC, duration: float | None = None,
                 truth_log: Path | None = None,
                 keep_running: Callable[[], bool] = lambda: True) -> None:
    """Serve the bus in real time until ``duration`` s have passed or ``keep_running`` is false.

    Frames are handled at their reception time stamps; drive ticks run on schedule, catching
    up if the process was held up. Waiting happens only in ``bus.recv``, never in control
    code.
    """
    # The log's time line is the drives' own: Unix time of their t = 0, taken with it, so
    # that it lines up with a host's session log (starting the log's writer takes a while).
    origin_ns, start = time.time_ns(), time.monotonic()
    log = McapLog(truth_log, time_origin_ns=origin_ns, profile="armreg") \
        if truth_log is not None else None
    if log is not None:
        # Every tick's angles, for their range between samples; a second's worth is plenty.
        rack.truth = TruthRecorder(len(rack.joints), keep_seconds=1.0)
        major, minor, patch = FIRMWARE_VERSION
        log.metadata("armreg-sim", {
            "firmware_version": f"{major}.{minor}.{patch}", "dbc_sha256": protocol.dbc_sha256(),
            "plant": rack.plant.source,
            "joints": json.dumps([vars(j) for j in rack.plant.joints])})
    next_truth, last_truth = 0.0, -math.inf
    origin, received = origin_ns / 1e9, 0.0  # a frame's Unix time stamp less origin: its time

    def send(frame: can.Message) -> None:
        bus.send(frame)
        rack.sent(frame, time.monotonic() - start)

    try:
        while keep_running():
            now = time.monotonic() - start
            if duration is not None and now >= duration:
                break
            msg = bus.recv(timeout=max(0.0, rack.next_tick - now))
            now = time.monotonic() - start
            if msg is not None:
                # A drive's CAN controller stamps a frame as it arrives: the drives take it at
                # its reception, after the ticks that fell before it, however late this loop
                # got to it (held up by a tick's work or the scheduler).
                received = min(now, max(received, msg.timestamp - origin))
                rack.tick_due(received, send)
                for answer in rack.handle(msg, received):
                    bus.send(answer)
            rack.tick_due(now, send)
            if log is not None and now >= next_truth:
                # The arm has moved on to the next tick (the drives' outputs hold until it):
                # the sample is stamped with the time of the state it shows.
                at = rack.next_tick
                log.write(TRUTH_TOPIC, TRUTH_SCHEMA, at,
                          truth_message(rack, last_truth, now))
                next_truth, last_truth = now + TRUTH_PERIOD, at
    finally:
        if log is not None:
            log.close()
