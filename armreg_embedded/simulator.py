"""The embedded simulated arm behind a Connection: the one place the host starts firmware_sim."""

from __future__ import annotations

from pathlib import Path

from armreg_embedded.connection import Connection
from firmware_sim.embedded import EmbeddedSimulator
from firmware_sim.hand import HandRoute
from firmware_sim.plant import load_plant


class _VirtualTime:
    """The simulator's virtual clock: waiting for a time runs the arm up to it."""

    def __init__(self, sim: EmbeddedSimulator) -> None:
        self._sim = sim

    def now(self) -> float:
        """Return virtual time, s."""
        return self._sim.now

    def wait_until(self, t: float) -> None:
        """Run drives, joints and bus up to t, s."""
        self._sim.advance_to(t)


class EmbeddedConnection(Connection):
    """A connection to the embedded simulator; ``simulator`` exposes the ground truth."""

    def __init__(self, sim: EmbeddedSimulator, description: str) -> None:
        super().__init__(sim.host_bus, _VirtualTime(sim), description, simulated=True)
        self.simulator = sim

    def close(self) -> None:
        """Shut the simulator down (idempotent)."""
        super().close()
        self.simulator.shutdown()


def open_embedded(plant: Path | None = None, hand: Path | None = None) -> EmbeddedConnection:
    """Start the embedded simulated arm in virtual time.

    Parameters
    ----------
    plant : Path or None
        Plant file; the paper's arm with friction when None.
    hand : Path or None
        Hand route for lead-through; no hand when None.
    """
    config = load_plant(plant)
    route = HandRoute.from_csv(hand) if hand is not None else None
    sim = EmbeddedSimulator(config, route)
    where = f"embedded simulator ({config.source}, hand {hand or 'none'})"
    return EmbeddedConnection(sim, where)
