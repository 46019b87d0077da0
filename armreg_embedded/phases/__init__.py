"""The phases of the method, one runner each over a session: identify, design, teach, playback.

Each runner is a small class over a :class:`~armreg_embedded.session.Session`: it fires the
supervisor's trigger, prepares the drives, runs the session loop with its own step and
set-point policy, and stores and logs what it made.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the session module imports no phase; the runners only hold a session
    from armreg_embedded.session import Session


def load_all() -> None:
    """Import every phase runner and what they report with, before the bus opens.

    Once the drives follow the host, an import between two cycles (scipy's signal package
    alone takes 0.4 s) holds the cycle up for longer than a drive's heartbeat timeout, and
    the drives are seen as lost: whatever opens a session loads the phases first.
    """
    import armreg_embedded.phases.design
    import armreg_embedded.phases.identify
    import armreg_embedded.phases.playback
    import armreg_embedded.phases.teach
    import armreg_embedded.report  # noqa: F401 - loaded now, not between cycles


class PhaseRunner:
    """A phase's runner over one session.

    Parameters
    ----------
    session : Session
        A started session.
    """

    def __init__(self, session: Session) -> None:
        self.session = session


def vars_of(record: Any) -> dict[str, Any]:
    """Return a dataclass's fields as a JSON-ready dict (tuples as lists, NaN as None)."""
    out: dict[str, Any] = {}
    for key, value in vars(record).items():
        if isinstance(value, float) and value != value:
            out[key] = None
        elif isinstance(value, tuple):
            out[key] = list(value)
        else:
            out[key] = value
    return out
