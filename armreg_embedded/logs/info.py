"""What a log says about its session: the ``armreg log info`` summary, its models and gains."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from armreg_embedded.logs.read import Phase, SessionLogFile, phases
from armreg_embedded.report import table
from dbc.typechecking import NodeId


def tabulate(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Format a table as the CLI does (report.table), or say there is nothing to show."""
    return table(header, rows) if rows else "(none)"


def _profile_joints(log: SessionLogFile) -> dict[str, Any]:
    """Return the joints of the last profile recorded in the log ({} if none)."""
    document = log.meta("profile").get("json")
    return dict(json.loads(document).get("joints", {})) if document else {}


def session_models(log: SessionLogFile) -> tuple[dict[NodeId, dict[str, Any]], str]:
    """Return the session's plant models per joint and where they come from.

    The models identified in the session (``/identify/fit``) if it identified any, else
    those of the profile it ran with (the last profile metadata record).
    """
    fits = {f["node_id"]: f["model"] for f in log.records("/identify/fit") if f["model"]}
    if fits:
        return fits, "identified in this session"
    joints = _profile_joints(log)
    return ({int(n): j["model"] for n, j in joints.items() if j.get("model")},
            "from the profile, not identified in this session")


def session_gains(log: SessionLogFile) -> tuple[dict[NodeId, dict[str, Any]], str]:
    """Return the session's gains per joint (``/design`` records, else the profile's)."""
    designs = {d["node_id"]: d for d in log.records("/design")}
    if designs:
        return designs, "designed in this session"
    joints = _profile_joints(log)
    return ({int(n): j["gains"] for n, j in joints.items() if j.get("gains")},
            "from the profile, not designed in this session")


def phases_table(log: SessionLogFile, stages: list[Phase]) -> str:
    """Tabulate supervisor phases: state, start and duration (s), why it was entered."""
    return tabulate(["state", "start s", "duration s", "reason"],
                    [[p.state, f"{log.seconds(p.start):.3f}", f"{p.duration_s:.3f}", p.reason]
                     for p in stages])


def info_text(log: SessionLogFile) -> str:
    """Describe a log: session, software, bus, duration, phases, topics, attachments."""
    meta = log.meta("armreg")
    lines = [f"log          {log.path}"]
    if meta:
        lines += [
            f"session      {meta.get('session', '–')}, started {meta.get('started', '–')} "
            f"on {meta.get('host', '–')}",
            f"software     armreg {meta.get('software_version', '–')}, protocol "
            f"{meta.get('protocol_version', '–')}",
            f"DBC sha256   {meta.get('dbc_sha256', '–')}",
            f"bus          {meta.get('bus', '–')}",
        ]
    else:
        lines.append(f"session      – (no armreg metadata: not a supervisor session log; "
                     f"written by {log.header.library or '?'})")
    lines.append(f"duration     {(log.end - log.start) / 1e9:.3f} s of the session clock, "
                 f"{log.message_count} messages")
    stages = phases(log)
    if stages:
        lines += ["", "phases (s from the first message):", phases_table(log, stages)]
    topics = [[t.topic, t.schema, t.messages] for t in log.topics()]
    lines += ["", "topics:", tabulate(["topic", "schema", "messages"], topics)]
    if log.attachments:
        attachments = [[a.name, a.media_type, len(a.data)] for a in log.attachments]
        lines += ["", "attachments:", tabulate(["name", "media type", "bytes"], attachments)]
    names = [m.name for m in log.metadata]
    counted = ", ".join(f"{n} ×{names.count(n)}" for n in dict.fromkeys(names))
    lines += ["", f"metadata     {counted or 'none'}"]
    return "\n".join(lines)

