"""The one base of every error the user can cause, shared by the host and the simulated drives."""

from __future__ import annotations


class ArmregError(Exception):
    """The base of every error the user can cause.

    A bad file (profile, route, plant, log), a wrong bus, an impossible spec, a drive that
    refuses: each is raised as a subclass of this with a message of one line that says what
    is wrong and where. The ``armreg`` command prints these as ``error: <message>`` and exits
    with code 1; any other exception is a bug and shows its traceback (``armreg --debug``
    shows the traceback of these too).

    Subclasses keep a second base where callers catch it (``class DesignError(ArmregError,
    ValueError)``), so code that catches ValueError or RuntimeError still does.
    """
