"""A CAN bus in virtual time: frames arbitrate by ID and last their transmission time.

Every port is a python-can bus. A frame sent at virtual time t waits until the bus is idle,
wins arbitration against the other waiting frames by lowest ID, occupies the bus for its
worst-case stuffed length at the bitrate, and reaches every other port when its last bit
is on the wire, time-stamped with that instant. Time moves only when the owner calls
:meth:`VirtualCanNetwork.deliver_until`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import can

from dbc.protocol import frame_bits


@dataclass
class _Queued:
    ready: float
    msg: can.Message
    sender: VirtualPort


@dataclass
class _InFlight:
    end: float
    queued: _Queued


class VirtualCanNetwork:
    """The wire shared by the ports, with its own virtual clock.

    Parameters
    ----------
    bitrate : int
        Nominal bitrate, bit/s.

    Attributes
    ----------
    now : float
        Current virtual time, s.
    busy_time : float
        Total time the wire carried frames, s (bus load = busy_time / now).
    frames : int
        Frames carried.
    """

    def __init__(self, bitrate: int) -> None:
        self.bitrate = bitrate
        self.now = 0.0
        self.busy_time = 0.0
        self.frames = 0
        self._ports: list[VirtualPort] = []
        self._waiting: list[_Queued] = []
        self._in_flight: _InFlight | None = None
        self._idle_from = 0.0
        self._durations: dict[tuple[int, bool], float] = {}

    def port(self, name: str) -> VirtualPort:
        """Return a new python-can bus attached to this wire."""
        port = VirtualPort(self, name)
        self._ports.append(port)
        return port

    def detach(self, port: VirtualPort) -> None:
        """Remove a port; frames no longer reach it (idempotent)."""
        if port in self._ports:
            self._ports.remove(port)

    def submit(self, msg: can.Message, sender: VirtualPort) -> None:
        """Queue a frame for transmission at the current virtual time."""
        self._waiting.append(_Queued(self.now, msg, sender))
        self._start_next(self.now)

    def deliver_until(self, t: float) -> None:
        """Advance the wire to time t, delivering every frame whose last bit is sent by then."""
        while self._in_flight is not None and self._in_flight.end <= t:
            done = self._in_flight
            self._in_flight = None
            self._idle_from = done.end
            self._deliver(done)
            self._start_next(done.end)
        self.now = max(self.now, t)

    def _start_next(self, t: float) -> None:
        # Arbitration happens when the wire goes idle: the lowest ID among the waiting wins.
        if self._in_flight is not None or not self._waiting:
            return
        waiting = self._waiting
        # Frames wait in the order they were submitted, at the wire's time, which never goes
        # back: the first is the earliest ready, and among equal IDs the first submitted.
        start = max(self._idle_from, waiting[0].ready, t)
        winner = waiting[0]
        for queued in waiting:
            if queued.ready > start:
                break
            if queued.msg.arbitration_id < winner.msg.arbitration_id:
                winner = queued
        waiting.remove(winner)
        duration = self._duration(winner.msg.dlc, winner.msg.is_extended_id)
        self._in_flight = _InFlight(start + duration, winner)
        self.busy_time += duration
        self.frames += 1

    def _duration(self, dlc: int, extended: bool) -> float:
        """Return how long a frame occupies the wire, s (worst-case stuffing)."""
        key = (dlc, extended)
        duration = self._durations.get(key)
        if duration is None:
            duration = self._durations[key] = frame_bits(dlc, extended) / self.bitrate
        return duration

    def _deliver(self, done: _InFlight) -> None:
        for port in self._ports:
            if port is not done.queued.sender or port.receive_own_messages:
                received = done.queued.msg.__copy__()
                received.timestamp = done.end
                received.is_rx = port is not done.queued.sender
                received.channel = port.channel_info
                port.inbox.append(received)


class VirtualPort(can.BusABC):
    """One node's python-can bus on a :class:`VirtualCanNetwork`.

    Receiving never waits: in virtual time nothing can arrive while the caller blocks, so
    ``recv`` returns what has arrived by the network's current time, or None.
    """

    def __init__(self, network: VirtualCanNetwork, name: str, receive_own_messages: bool = False,
                 **kwargs: Any) -> None:
        super().__init__(channel=name, **kwargs)
        self.channel_info = name
        self.receive_own_messages = receive_own_messages
        self.inbox: deque[can.Message] = deque()
        self._network = network

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue a frame on the wire at the network's current time."""
        self._network.submit(msg, self)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Return the next frame received by now, or None; never waits."""
        while True:
            msg, already_filtered = self._recv_internal(timeout)
            if msg is None or already_filtered or self._matches_filters(msg):
                return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.inbox.popleft() if self.inbox else None), False

    def shutdown(self) -> None:
        """Detach from the network (idempotent)."""
        self._network.detach(self)
        super().shutdown()
