"""The host cycle on its own, on a scripted bus: frames in, subscribers, set-points, heartbeat."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import can
import pytest

from armreg_embedded.cycle import (
    FRAME_TIME,
    REJECTIONS_KEPT,
    Feedback,
    HostCycle,
    SendPolicy,
    SetPoint,
)
from dbc import protocol
from dbc.protocol import FrameBuilder, RejectReason
from dbc.timing import period
from tests.conftest import load_tool

BENCH = Path(__file__).resolve().parents[1] / "tools" / "bench_cycle.py"
NODES = protocol.drive_nodes()
CYCLE = period("SETPOINT", NODES[0])


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    return load_tool(BENCH)  # the scripted bus and clock


@pytest.fixture
def scripted(bench: ModuleType) -> Iterator[tuple[HostCycle, can.BusABC]]:
    bus = bench.ScriptedBus()
    cycle = HostCycle(bus, bench.SteppedClock(), NODES, host_state=lambda: 3)
    yield cycle, bus
    bus.shutdown()


def _sent(bus: can.BusABC, kind: str) -> list[can.Message]:
    ids = {protocol.frame_id(kind, n) for n in NODES} if kind != "HOST_HEARTBEAT" else {
        protocol.frame_id(kind)}
    return [m for m in bus.sent if m.arbitration_id in ids]


def _cycles(cycle: HostCycle, count: int, setpoints: dict[int, SetPoint] | None = None) -> None:
    """Run whole cycles one period apart, each commanding the same set-points."""
    def decide(now: float) -> bool:
        cycle.command(setpoints or {})
        return False

    for _ in range(count):
        cycle.once(decide)
        cycle.clock.wait_until(cycle.clock.now() + CYCLE)


def test_frames_in_are_decoded_and_reach_subscribers_until_cancelled(
        bench: ModuleType, scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    builder = FrameBuilder()  # one sender: its alive counters run on
    seen: list[tuple[int, Feedback]] = []
    frames: list[tuple[int, bool]] = []
    subscription = cycle.subscribe_feedback(lambda node, fb: seen.append((node, fb)))
    with cycle.subscribe_frames(lambda msg, tx: frames.append((msg.arbitration_id, tx))):
        bus.inbox.extend(bench.feedback_frames(builder, 0.0, 12.5))
        assert cycle.once(lambda now: True)  # done: received, nothing sent
    assert [node for node, _ in seen] == list(NODES)
    assert all(fb.position == pytest.approx(12.5, abs=1e-3) and fb.velocity == 10.0
               for _, fb in seen)
    assert cycle.clients[NODES[0]].feedback == seen[0][1]
    assert frames == [(protocol.frame_id("FEEDBACK", n), False) for n in NODES]
    assert bus.sent == []
    subscription.cancel()
    subscription.cancel()  # idempotent
    bus.inbox.extend(bench.feedback_frames(builder, 0.002, 13.0))
    cycle.once(lambda now: False)
    assert len(seen) == len(NODES) and len(frames) == len(NODES)  # neither hook called again
    assert cycle.clients[NODES[0]].feedback is not None
    assert cycle.clients[NODES[0]].feedback.position == pytest.approx(13.0, abs=1e-3)


def test_streamed_set_points_go_out_once_per_cycle(
        scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    cycle.policy = SendPolicy.STREAM
    _cycles(cycle, 5, {n: SetPoint(1.0) for n in NODES})
    sent = _sent(bus, "SETPOINT")
    assert len(sent) == 5 * len(NODES)
    assert [m.arbitration_id for m in sent[:3]] == [protocol.frame_id("SETPOINT", n)
                                                     for n in NODES]


@pytest.mark.parametrize("queues_frames", [True, False], ids=["CAN wire", "network"])
def test_a_set_point_is_for_when_it_reaches_its_drive(bench: ModuleType,
                                                      queues_frames: bool) -> None:
    bus, clock = bench.ScriptedBus(), bench.SteppedClock()
    cycle = HostCycle(bus, clock, NODES, host_state=lambda: 3, queues_frames=queues_frames)
    spacing = 180e-6  # the host's own time to send a frame, as the clock sees it
    sent = bus.send
    bus.send = lambda msg, timeout=None: (sent(msg), clock.wait_until(clock.t + spacing))
    cycle.policy = SendPolicy.STREAM

    def decide(now: float) -> bool:
        cycle.command({n: SetPoint(10.0, 50.0) for n in NODES})  # 10 deg, moving at 50 deg/s
        return False

    cycle.once(decide)
    checker = protocol.FrameChecker(protocol.frame_ids(NODES, ["HOST"]), cycle.owner)
    positions = [checker.check(m).signals["position"]  # type: ignore[union-attr]
                 for m in _sent(bus, "SETPOINT")]
    # On a CAN wire the frames queue behind each other at the bitrate, whenever the host
    # hands them over: planned for their place in the burst, they go out as commanded. On a
    # network each leaves when it is sent: all are planned one frame time after the cycle
    # and each goes along its velocity by how much later than the first it left.
    assert [cycle.arrival_after(k) for k in range(3)] == (
        [(k + 1) * FRAME_TIME for k in range(3)] if queues_frames else [FRAME_TIME] * 3)
    expected = [10.0 + (0.0 if queues_frames else 50.0 * spacing * k) for k in range(3)]
    assert positions == pytest.approx(expected, abs=1e-3)  # the DBC's position resolution
    bus.shutdown()


@pytest.mark.parametrize("queues_frames", [True, False], ids=["CAN wire", "network"])
def test_feedback_is_stamped_with_its_burst_and_each_tick_has_its_own(
        bench: ModuleType, queues_frames: bool) -> None:
    bus, clock = bench.ScriptedBus(), bench.SteppedClock()
    cycle = HostCycle(bus, clock, NODES, host_state=lambda: 3, queues_frames=queues_frames)
    builder = FrameBuilder()
    sampled: dict[int, list[float]] = {n: [] for n in NODES}
    cycle.subscribe_feedback(lambda node, fb: sampled[node].append(fb.sampled))
    # Two ticks' frames: back to back on the wire, one frame time apart each; on a network
    # 30 us apart, and the second tick's handed over right after the first's (a backlog).
    spacing = FRAME_TIME if queues_frames else 30e-6
    ticks = (0.001, 0.001 + 3 * spacing + (0.001 if queues_frames else 30e-6))
    for tick in ticks:
        for k, frame in enumerate(bench.feedback_frames(builder, 0.0, 1.0)):
            frame.timestamp = tick + FRAME_TIME + k * spacing
            bus.inbox.append(frame)
    cycle.once(lambda now: True)
    for node in NODES:  # every drive's two samples: stamped with their own burst's start
        assert sampled[node] == pytest.approx(list(ticks), abs=1e-9), node
    bus.shutdown()


def test_set_points_on_change_go_out_only_when_they_change(
        scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    _cycles(cycle, 5, {1: SetPoint(1.0)})
    assert len(_sent(bus, "SETPOINT")) == 1
    _cycles(cycle, 3, {1: SetPoint(2.0), 2: SetPoint(2.0)})
    assert len(_sent(bus, "SETPOINT")) == 3
    decoded = protocol.FrameChecker(protocol.frame_ids(NODES, ["HOST"]), cycle.owner).check(
        _sent(bus, "SETPOINT")[-1])
    assert isinstance(decoded, protocol.Frame) and decoded.signals["position"] == 2.0
    cycle.release([1])  # drive 1 took its own position: the same command goes out again
    _cycles(cycle, 2, {1: SetPoint(2.0)})
    assert len(_sent(bus, "SETPOINT")) == 4
    cycle.stop_commanding()
    _cycles(cycle, 2, {})
    assert len(_sent(bus, "SETPOINT")) == 4


def test_heartbeat_goes_out_at_the_dbc_period(scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    heartbeat = period("HOST_HEARTBEAT")
    _cycles(cycle, round(10 * heartbeat / CYCLE))
    beats = _sent(bus, "HOST_HEARTBEAT")
    assert len(beats) == 10
    assert [b.timestamp for b in beats] == pytest.approx([k * heartbeat for k in range(10)])
    checker = protocol.FrameChecker(protocol.frame_ids([None], ["HOST"]))
    decoded = checker.check(beats[0])
    assert isinstance(decoded, protocol.Frame) and decoded.signals["host_state"] == 3


def _good_and_short(bench: ModuleType) -> tuple[can.Message, can.Message]:
    """Return a good FEEDBACK frame and the same frame cut to four bytes (a bad DLC)."""
    good, *_ = bench.feedback_frames(FrameBuilder(), 0.0, 5.0)
    return good, can.Message(arbitration_id=good.arbitration_id, data=good.data[:4],
                             is_extended_id=False, timestamp=0.0)


def test_rejected_frames_are_counted_and_not_acted_on(
        bench: ModuleType, scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    good, short = _good_and_short(bench)
    again = can.Message(arbitration_id=good.arbitration_id, data=good.data,
                        is_extended_id=False, timestamp=0.001)
    seen: list[int] = []
    cycle.subscribe_feedback(lambda node, fb: seen.append(node))
    bus.inbox.extend([short, good, again])
    cycle.once(lambda now: True)
    assert [r.reason for r in cycle.rejections] == [RejectReason.BAD_DLC,
                                                    RejectReason.REPEATED_COUNTER]
    assert seen == [NODES[0]]  # the good frame only
    assert all(c.feedback is None for c in cycle.clients.values() if c.node_id != NODES[0])


def test_a_hostile_bus_cannot_grow_the_rejections(
        bench: ModuleType, scripted: tuple[HostCycle, can.BusABC]) -> None:
    cycle, bus = scripted
    _, short = _good_and_short(bench)
    bus.inbox.extend([short] * (3 * REJECTIONS_KEPT))
    cycle.once(lambda now: True)
    assert len(cycle.rejections) == REJECTIONS_KEPT  # the latest kept with their details
    assert cycle.rejected == {RejectReason.BAD_DLC: 3 * REJECTIONS_KEPT}  # every one counted
