"""The drive rack's ground truth: exact where kept, bounded however long it runs, timed right."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest

from dbc.protocol import DriveCommand, DriveMode
from firmware_sim.rack import TruthRecorder
from firmware_sim.realtime import truth_message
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
