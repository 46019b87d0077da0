"""Type aliases shared across armreg."""

#: A node id on the bus (1 … 15 for drives).
NodeId = int

#: Seconds on the clock the caller runs on (virtual or monotonic real time).
Seconds = float
