"""The arm in-process: the drive rack on a virtual-time CAN bus, as fast as the CPU allows.

The host gets a python-can bus (:attr:`EmbeddedSimulator.host_bus`) and moves time by
:meth:`EmbeddedSimulator.advance_to`. Nothing here is random: the same plant, hand route and
host behaviour give the same frames, bit for bit.
"""

from __future__ import annotations

import can

from dbc import protocol
from firmware_sim.hand import HandRoute
from firmware_sim.plant import PlantConfig
from firmware_sim.rack import DriveRack, TruthRecorder
from firmware_sim.virtual_can import VirtualCanNetwork


class EmbeddedSimulator:
    """Three simulated drives and their joints behind a virtual-time python-can bus.

    Parameters
    ----------
    plant : PlantConfig
        The joints to simulate.
    hand_route : HandRoute or None
        The operator's hand route for lead-through.
    bitrate : int or None
        Bus bitrate, bit/s; the DBC's ``Baudrate`` when None.
    """

    def __init__(self, plant: PlantConfig, hand_route: HandRoute | None = None,
                 bitrate: int | None = None) -> None:
        self.network = VirtualCanNetwork(bitrate or protocol.bitrate())
        self.rack = DriveRack(plant, hand_route)
        self.rack.truth = TruthRecorder(len(self.rack.joints))
        self._drive_port = self.network.port("drives")
        self.host_bus: can.BusABC = self.network.port("host")

    @property
    def now(self) -> float:
        """Virtual time, s."""
        return self.network.now

    def advance_to(self, t: float) -> None:
        """Run drives, joints and bus up to virtual time t, s."""
        while self.rack.next_tick <= t:
            tick = self.rack.next_tick
            self._exchange(tick)
            self.rack.tick_due(tick, self._drive_port.send)
        self._exchange(t)

    def _exchange(self, t: float) -> None:
        """Deliver the wire up to t and let the drives answer what reached them."""
        self.network.deliver_until(t)
        while (msg := self._drive_port.recv(0.0)) is not None:
            for answer in self.rack.handle(msg, msg.timestamp):
                self._drive_port.send(answer)

    def shutdown(self) -> None:
        """Detach both ports from the wire (idempotent)."""
        self.host_bus.shutdown()
        self._drive_port.shutdown()

    def __enter__(self) -> EmbeddedSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
