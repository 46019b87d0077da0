"""Session logs after the fact: read, summarise, plot, export and compare them.

A session log (``armreg-<session>.mcap``, see docs/log-format.md) is read through
:class:`~armreg_embedded.logs.read.SessionLogFile` (its summary with the ``mcap`` library,
its chunks parsed in one pass); a ``.mcap.active``
leftover of a crash is first salvaged by :mod:`armreg_embedded.salvage`. One module per job
of ``armreg log``: :mod:`.read` (the file, its messages and phases), :mod:`.info` (what a
session did, the summary), :mod:`.report` (figures and report.md, the only one that loads
matplotlib), :mod:`.export` (CSV, candump) and :mod:`.compare` (two sessions side by side).
"""
