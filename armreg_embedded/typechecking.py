"""Type aliases shared across armreg."""

from collections.abc import Mapping

#: Signal values of one frame, physical units as the DBC states them (deg, V, …).
SignalValues = Mapping[str, float]

#: A node id on the bus (1 … 15 for drives).
NodeId = int

#: Seconds on the clock the caller runs on (virtual or monotonic real time).
Seconds = float
