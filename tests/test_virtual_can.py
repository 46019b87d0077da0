"""The virtual-time bus: arbitration by ID, transmission time at the bitrate, no self-echo."""

from __future__ import annotations

import can
import pytest

from dbc.protocol import frame_bits
from firmware_sim.virtual_can import VirtualCanNetwork


def _frame(can_id: int) -> can.Message:
    return can.Message(arbitration_id=can_id, data=bytes(8), is_extended_id=False)


def test_frames_arbitrate_by_id_and_take_their_wire_time() -> None:
    network = VirtualCanNetwork(1_000_000)
    a, b = network.port("a"), network.port("b")
    a.send(_frame(0x300))  # starts at once: the wire is idle
    a.send(_frame(0x200))
    a.send(_frame(0x100))  # waits, then beats 0x200 at the next arbitration
    network.deliver_until(1.0)
    got = [b.recv(0.0) for _ in range(3)]
    assert [m.arbitration_id for m in got if m] == [0x300, 0x100, 0x200]
    bit = 1e-6
    assert [m.timestamp for m in got if m] == pytest.approx(
        [frame_bits(8) * bit * k for k in (1, 2, 3)])
    assert a.recv(0.0) is None  # a sender does not hear itself
    assert network.busy_time == pytest.approx(3 * 135e-6)
    a.shutdown()
    b.shutdown()
    b.shutdown()  # idempotent


def test_nothing_arrives_before_its_last_bit() -> None:
    network = VirtualCanNetwork(500_000)
    a, b = network.port("a"), network.port("b")
    a.send(_frame(0x10))
    network.deliver_until(135 * 2e-6 - 1e-9)
    assert b.recv(0.0) is None
    network.deliver_until(135 * 2e-6)
    assert b.recv(0.0) is not None
    a.shutdown()
    b.shutdown()
