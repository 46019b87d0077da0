"""The drive rack's ground-truth recorder: exact where kept, bounded however long it runs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from firmware_sim.rack import TruthRecorder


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
