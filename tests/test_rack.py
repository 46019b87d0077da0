"""The drive rack: its ground truth (exact where kept, bounded, timed right) and real time."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np
import pytest

from dbc import protocol
from dbc.parameters import PARAM_IDS
from dbc.protocol import DriveCommand, DriveMode, FrameBuilder, ParamOperation
from firmware_sim.plant import IDEAL_PLANT, load_plant
from firmware_sim.rack import DriveRack, TruthRecorder
from firmware_sim.realtime import run_realtime, truth_message
from tests.conftest import BareHost


@dataclass
class _Joint:
    angle_deg: float


def test_truth_is_kept_for_its_window_and_no_more() -> None:
    keep, period = 1.0, 0.001
    joints = [_Joint(0.0), _Joint(0.0)]
    truth = TruthRecorder(len(joints), keep_seconds=keep)
    longest = 0
    for k in range(5001):  # five windows
        t = k * period
        joints[0].angle_deg, joints[1].angle_deg = 10.0 * t, -3.0 * t
        truth.record(t, joints)
        longest = max(longest, len(truth.t))
    assert longest <= round(2 * keep / period) + 2
    assert truth.t[-1] == pytest.approx(5.0)
    assert truth.t[0] <= 5.0 - keep
    recent = np.array([4.2, 4.5005, 5.0])
    np.testing.assert_allclose(truth.angle_at(0, recent), 10.0 * recent, atol=1e-9)
    np.testing.assert_allclose(truth.angle_at(1, recent), -3.0 * recent, atol=1e-9)
    with pytest.raises(ValueError, match="no longer kept"):
        truth.angle_at(0, [1.0])


def test_a_truth_sample_shows_the_arm_at_its_next_tick_and_each_drives_reference(
        make_host: Callable[..., BareHost]) -> None:
    host = make_host()
    start = host.last("FEEDBACK", 1).signals["position"]
    host.command(1, DriveCommand.SHUTDOWN)
    host.command(1, DriveCommand.ENABLE, DriveMode.POSITION)
    host.run(0.05)
    host.send("SETPOINT", 1, position=start + 2.0, velocity=0.0, voltage=0.0)
    host.run(0.3)
    rack = host.sim.rack
    assert rack.truth is not None
    sample = truth_message(rack, host.sim.now - 0.01, host.sim.now)["joints"]
    # Drive 1's law follows the set-point (held: no velocity to run on); drive 2 is disabled.
    assert sample[0]["reference_deg"] == pytest.approx(start + 2.0)
    assert sample[1]["reference_deg"] is None
    # The arm was moved on to the next tick: that tick records the angle the sample shows.
    due = rack.next_tick
    assert due > host.sim.now
    host.sim.advance_to(due)
    assert rack.truth.t[-1] == pytest.approx(due)
    assert [column[-1] for column in rack.truth.angles] == [j["angle_deg"] for j in sample]


class _LateBus(can.BusABC):
    """A frame arrives after a while, and the process that reads it is then held up (not
    scheduled) for ``late`` s before the read returns it."""

    def __init__(self, frame: can.Message, after: float, late: float) -> None:
        super().__init__(channel="late")
        self.frame, self.late, self.sent = frame, late, []
        self._arrives = time.time() + after
        self.handed_over: float | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        now = time.time()
        if self.handed_over is None and now >= self._arrives:
            self.frame.timestamp = now  # the kernel's reception stamp
            time.sleep(self.late)
            self.handed_over = time.time()
            return self.frame, False
        time.sleep(min(timeout or 0.0, 0.001))
        return None, False


def test_the_real_time_drives_take_a_frame_at_its_reception_after_the_ticks_before_it() -> None:
    request = FrameBuilder().build("PARAM_REQUEST", 1, param_id=PARAM_IDS["kp"],
                                   operation=ParamOperation.READ, value=0.0)
    rack = DriveRack(load_plant(IDEAL_PLANT))
    bus = _LateBus(request, after=0.05, late=0.02)
    started = time.time()
    try:
        run_realtime(rack, bus, duration=0.1)
    finally:
        bus.shutdown()
    answer = next(m for m in bus.sent if m.arbitration_id == protocol.frame_id(
        "PARAM_RESPONSE", 1))
    assert bus.handed_over is not None
    # Answered at its reception, in the drives' time (from their start): 20 ms before the
    # loop got to it, within the start's own few ms.
    reception = bus.frame.timestamp - started
    assert bus.handed_over - bus.frame.timestamp >= bus.late
    assert reception - 0.005 < answer.timestamp < reception + 0.001
    # The ticks the hold-up kept back ran once it was over: those before the reception
    # before the answer, the later ones after it.
    feedback = protocol.frame_id("FEEDBACK", 1)
    place = bus.sent.index(answer)
    assert all(m.timestamp <= answer.timestamp for m in bus.sent[:place]
               if m.arbitration_id == feedback)
    assert all(m.timestamp > answer.timestamp for m in bus.sent[place:]
               if m.arbitration_id == feedback)
