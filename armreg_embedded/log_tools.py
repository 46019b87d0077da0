"""Session logs after the fact: salvage a crashed one, summarise, plot, export and compare them.

A session log (``armreg-<session>.mcap``, see docs/log-format.md) is read with the plain
``mcap`` library. A finished log is opened through its summary (:class:`SessionLogFile`); a
``.mcap.active`` leftover of a crash has none and may end inside a record, so
:func:`salvage` reads it with the stream reader up to its last complete record and writes a
finished log from what it kept. The analyses are what the CLI's ``armreg log`` prints or
writes: :func:`info_text`, :func:`write_report`, :func:`export_csv`, :func:`export_candump`
and :func:`compare_text`.
"""

from __future__ import annotations

import csv
import itertools
import json
import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import McapReader, make_reader
from mcap.records import Attachment, Metadata

from armreg_embedded.fit import JointModel, StepResponse, predict_step
from armreg_embedded.report import (
    models_table,
    playback_label,
    table,
    tracking_table,
)
from armreg_embedded.salvage import LogError
from dbc import protocol
from dbc.mcap_log import ACTIVE_SUFFIX
from dbc.protocol import ParamError
from dbc.typechecking import NodeId

#: Payloads and other short lists up to this many items become one CSV column per item.
SHORT_LIST = 8


def _tabulate(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """Format a table as the CLI does (report.table), or say there is nothing to show."""
    return table(header, rows) if rows else "(none)"


# -- reading -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Logged:
    """One logged message.

    Attributes
    ----------
    topic : str
        Channel topic.
    log_time, publish_time : int
        When it was logged and when it was produced, ns since the Unix epoch.
    data : dict
        The decoded JSON message.
    """

    topic: str
    log_time: int
    publish_time: int
    data: dict[str, Any]


@dataclass(frozen=True)
class TopicInfo:
    """A channel of a log: topic, schema title and how many messages it holds."""

    topic: str
    schema: str
    messages: int


@dataclass(frozen=True)
class Phase:
    """A stretch of a session in one supervisor state.

    Attributes
    ----------
    state : str
        Supervisor state.
    start, end : int
        Entered and left, ns since the Unix epoch (the log's end for the last phase).
    reason : str
        Why it was entered.
    """

    state: str
    start: int
    end: int
    reason: str

    @property
    def duration_s(self) -> float:
        """Length, s."""
        return (self.end - self.start) / 1e9


class SessionLogFile:
    """A finished MCAP log (a session log or the simulator's ground truth), opened for reading.

    Parameters
    ----------
    path : Path
        The ``.mcap`` file.

    Raises
    ------
    LogError
        If it cannot be read, is no MCAP file, or is an unfinished leftover.
    """

    def __init__(self, path: Path) -> None:
        if path.name.endswith(ACTIVE_SUFFIX):
            raise LogError(f"{path} is the leftover of a crashed session: run "
                           f"'armreg log recover {path}' first")
        self.path = path
        try:
            self._stream: IO[bytes] = open(path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LogError(f"{path}: {exc.strerror}") from None
        try:
            self._reader: McapReader = make_reader(self._stream)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
            if summary is None or summary.statistics is None:
                raise LogError(f"{path} has no summary: not a finished log")
            self.metadata: list[Metadata] = list(self._reader.iter_metadata())
            self.attachments: list[Attachment] = list(self._reader.iter_attachments())
        except InvalidMagic:
            self._stream.close()
            raise LogError(f"{path} is not an MCAP file") from None
        except (McapError, ValueError, struct.error) as exc:
            self._stream.close()
            raise LogError(f"{path} is not a readable MCAP log ({exc})") from None
        except LogError:
            self._stream.close()
            raise
        self._summary = summary
        self._statistics = summary.statistics

    def close(self) -> None:
        """Close the file."""
        self._stream.close()

    def __enter__(self) -> SessionLogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def start(self) -> int:
        """Log time of the first message, ns since the Unix epoch."""
        return int(self._statistics.message_start_time)

    @property
    def end(self) -> int:
        """Log time of the last message, ns since the Unix epoch."""
        return int(self._statistics.message_end_time)

    @property
    def message_count(self) -> int:
        """Messages in the log."""
        return int(self._statistics.message_count)

    def seconds(self, log_time: int) -> float:
        """Return a log time as s from the first message."""
        return (log_time - self.start) / 1e9

    def meta(self, name: str) -> dict[str, str]:
        """Return the last metadata record of that name ({} if there is none)."""
        return next((m.metadata for m in reversed(self.metadata) if m.name == name), {})

    def topics(self) -> list[TopicInfo]:
        """Return the channels in topic order with their schema titles and message counts."""
        counts = self._statistics.channel_message_counts
        schemas = self._summary.schemas
        return sorted(
            (TopicInfo(c.topic, schemas[c.schema_id].name if c.schema_id in schemas else "",
                       int(counts.get(c.id, 0)))
             for c in self._summary.channels.values()), key=lambda t: t.topic)

    def messages(self, topics: Iterable[str] | None, start: int | None = None,
                 end: int | None = None, in_time_order: bool = True) -> Iterator[Logged]:
        """Yield the messages of some topics, decoded.

        Parameters
        ----------
        topics : iterable of str or None
            Topics to read; every topic when None.
        start, end : int or None
            Only messages logged at or after ``start`` and before ``end``, ns.
        in_time_order : bool
            In log-time order; False is faster and yields them in the order written.
        """
        for _, channel, message in self._reader.iter_messages(
                topics=None if topics is None else list(topics), starting_at=start,
                ending_before=end, log_time_order=in_time_order):
            yield Logged(channel.topic, message.log_time, message.publish_time,
                         json.loads(message.data))

    def records(self, topic: str) -> list[dict[str, Any]]:
        """Return every message of a topic, decoded, in log-time order."""
        return [m.data for m in self.messages([topic])]


# -- what a session did ------------------------------------------------------------------------


def phases(log: SessionLogFile) -> list[Phase]:
    """Return the supervisor phases of a session from its ``/supervisor/state`` changes."""
    changes = list(log.messages(["/supervisor/state"]))
    if not changes:
        return []
    out = [Phase(changes[0].data["source"], log.start, changes[0].log_time, "session start")]
    for change, following in zip(changes, [*changes[1:], None], strict=True):
        end = following.log_time if following is not None else log.end
        out.append(Phase(change.data["dest"], change.log_time, end, change.data["reason"]))
    return out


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


def _drive_parameters(log: SessionLogFile, before: int) -> dict[NodeId, dict[str, float]]:
    """Return the drive parameters each drive reported (PARAM_RESPONSE frames) before a time.

    The identification steps do not carry the drive's voltage limit, loop rate and encoder
    resolution; the host read them from the drives at start-up, and the answers are in the
    raw frames.
    """
    db = protocol.database()
    kinds = {m.frame_id: m for m in db.messages if m.name.endswith("_PARAM_RESPONSE")}
    names = protocol.value_table("PARAM_REQUEST", "param_id")
    found: dict[NodeId, dict[str, float]] = {}
    for frame in log.messages(["/can/rx"], end=before):
        message = kinds.get(frame.data["id"])
        if message is None:
            continue
        decoded = message.decode(bytes(frame.data["data"]), decode_choices=False)
        signals = {k: float(v) for k, v in dict(decoded).items() if isinstance(v, int | float)}
        if int(signals["error"]) == ParamError.OK:
            node = int(message.name.removeprefix("DRIVE").split("_")[0])
            found.setdefault(node, {})[names[int(signals["param_id"])]] = signals["value"]
    return found


def _phases_table(log: SessionLogFile, stages: list[Phase]) -> str:
    return _tabulate(["state", "start s", "duration s", "reason"],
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
        lines += ["", "phases (s from the first message):", _phases_table(log, stages)]
    topics = [[t.topic, t.schema, t.messages] for t in log.topics()]
    lines += ["", "topics:", _tabulate(["topic", "schema", "messages"], topics)]
    if log.attachments:
        attachments = [[a.name, a.media_type, len(a.data)] for a in log.attachments]
        lines += ["", "attachments:", _tabulate(["name", "media type", "bytes"], attachments)]
    names = [m.name for m in log.metadata]
    counted = ", ".join(f"{n} ×{names.count(n)}" for n in dict.fromkeys(names))
    lines += ["", f"metadata     {counted or 'none'}"]
    return "\n".join(lines)


# -- report ------------------------------------------------------------------------------------


def _figure(rows: int, title: str, share_time: bool = True) -> tuple[Figure, list[Axes]]:
    """Return a figure of ``rows`` stacked panels (sharing the time axis unless told not to)."""
    figure = Figure(figsize=(10.0, 3.4 * rows), layout="constrained")
    axes = list(figure.subplots(rows, 1, sharex=share_time, squeeze=False)[:, 0])
    figure.suptitle(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return figure, axes


def _step_colours(steps: Sequence[dict[str, Any]]) -> list[Any]:
    """Return one colour per step by its amplitude (the same for a step and its return)."""
    amplitudes = [abs(s["step_deg"]) for s in steps]
    top = max(amplitudes, default=1.0) or 1.0
    colormap = matplotlib.colormaps["viridis"]
    return [colormap(0.9 * a / top) for a in amplitudes]


def _plot_identification(node: NodeId, steps: list[dict[str, Any]], out: Path) -> Path:
    """Plot every identification step of a joint: angle from the start against time."""
    figure, (ax,) = _figure(1, f"Joint {node}: identification steps under P control "
                               f"(P = {steps[0]['p_gain']:g} V/deg)")
    for step, colour in zip(steps, _step_colours(steps), strict=True):
        ax.plot(step["t"], step["y"], color=colour, linewidth=1.2,
                linestyle="-" if step["step_deg"] > 0 else "--",
                label=f"{step['step_deg']:+.0f} deg")
    ax.set_xlabel("time from the step, s")
    ax.set_ylabel("angle from the start, deg")
    ax.legend(title="set-point step", ncols=2, fontsize="small", loc="center left",
              bbox_to_anchor=(1.01, 0.5))
    path = out / f"identify_joint{node}.png"
    figure.savefig(path, dpi=110)
    return path


def _step_response(step: dict[str, Any], drive: dict[str, float]) -> StepResponse:
    """Rebuild the StepResponse of a logged identification step."""
    return StepResponse(
        t=np.asarray(step["t"], dtype=float), y=np.asarray(step["y"], dtype=float),
        step_deg=step["step_deg"], p_gain=step["p_gain"], v_max=drive["voltage_limit"],
        quantum_deg=360.0 / drive["counts_per_rev"], loop_hz=drive["loop_rate"],
        start_error_deg=step["start_setpoint_deg"] - step["start_angle_deg"])


def _plot_model(node: NodeId, steps: list[dict[str, Any]], model: dict[str, Any],
                drive: dict[str, float], out: Path) -> Path:
    """Plot the simulated model over every measured step, its residuals and RMS miss per step.

    On an arm that is its own model the residuals are encoder quantisation; on a real arm
    they show what the second-order model leaves out (coupling, a pose-dependent inertia),
    so they are drawn as curves and, per step, against what quantisation alone leaves
    (q/sqrt(12)).
    """
    plant = JointModel(model["K"], model["a"], model.get("coulomb", 0.0))
    figure, (top, middle, bottom) = _figure(
        3, f"Joint {node}: identified model {plant.K:.1f}/(s(s+{plant.a:.2f})), Coulomb "
           f"{plant.coulomb:.3f} V, simulated over the measured steps", share_time=False)
    colours = _step_colours(steps)
    misses = []
    for step, colour in zip(steps, colours, strict=True):
        response = _step_response(step, drive)
        predicted = predict_step(plant, response)
        misses.append(float(np.sqrt(np.mean((response.y - predicted) ** 2))))
        top.plot(response.t, response.y, color=colour, linewidth=2.5, alpha=0.6)
        top.plot(response.t, predicted, color="black", linewidth=0.8, linestyle="--")
        middle.plot(response.t, response.y - predicted, color=colour, linewidth=0.8)
    middle.set_xlabel("time from the step, s")
    middle.set_ylabel("measured − model, deg")
    top.plot([], [], color="grey", linewidth=2.5, alpha=0.6, label="measured (colour: step)")
    top.plot([], [], color="black", linewidth=0.8, linestyle="--", label="model, simulated")
    top.set_xlabel("time from the step, s")
    top.set_ylabel("angle from the start, deg")
    top.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize="small")
    labels = [f"{s['step_deg']:+.0f}" for s in steps]
    bottom.bar(range(len(steps)), misses, color=colours, label="RMS of measured − model")
    bottom.axhline(360.0 / drive["counts_per_rev"] / np.sqrt(12.0), color="red",
                   linestyle=":", label="encoder quantisation alone, q/√12")
    bottom.set_xticks(range(len(steps)), labels, fontsize="small")
    bottom.set_xlabel("set-point step, deg (in the order run)")
    bottom.set_ylabel("RMS miss, deg")
    bottom.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize="small")
    path = out / f"model_joint{node}.png"
    figure.savefig(path, dpi=110)
    return path


@dataclass
class _Tracking:
    """One joint's logged states during one playback phase."""

    t: np.ndarray
    position: np.ndarray
    setpoint: np.ndarray
    error: np.ndarray


def _tracking(log: SessionLogFile, node: NodeId, phase: Phase) -> _Tracking:
    """Return a joint's position, reference and error during a playback phase.

    The playback's own samples (``/playback/tracking``: the reference the drive followed at
    each sample's instant) when the log has them; else the joint states, whose set-point is
    the last one commanded and so carries speed × the frame's timing as well.
    """
    tracked = [(m.log_time, m.data["position_deg"], m.data["reference_deg"],
                m.data["reference_deg"] - m.data["position_deg"])
               for m in log.messages(["/playback/tracking"], phase.start, phase.end)
               if m.data["node_id"] == node]
    rows = tracked or [
        (m.log_time, m.data["position_deg"], m.data["setpoint_deg"], m.data["error_deg"])
        for m in log.messages([f"/joint/{node}/state"], phase.start, phase.end)]
    # None (no set-point yet) becomes NaN, which the plots leave out.
    t, position, setpoint, error = np.array(rows, dtype=float).reshape(-1, 4).T
    return _Tracking((t - phase.start) / 1e9, position, setpoint, error)


#: The error panel's range covers this share of the samples, so that a stray sample (the stale
#: set-point logged before the playback streams) does not flatten the rest.
ERROR_RANGE_SHARE = 0.99


def _plot_playback(node: NodeId, runs: list[tuple[str, _Tracking, dict[str, Any]]],
                   out: Path) -> Path:
    """Plot a joint's regenerated motion and logged error during every playback."""
    figure, (top, bottom) = _figure(2, f"Joint {node}: regenerated motion during playback")
    colours = matplotlib.colormaps["tab10"]
    for k, (label, run, joint) in enumerate(runs):
        top.plot(run.t, run.position, color=colours(k), linewidth=1.5,
                 label=f"position, {label}")
        bottom.plot(run.t, run.error, color=colours(k), linewidth=0.8,
                    label=f"{label} (playback report: RMS {joint['rms_deg']:.2g} deg, "
                          f"max {joint['max_err_deg']:.2g} deg)")
    top.plot(runs[0][1].t, runs[0][1].setpoint, color="black", linewidth=0.8,
             linestyle="--", label=f"commanded set-point, {runs[0][0]}")
    top.set_ylabel("joint angle, deg")
    top.legend(fontsize="small", loc="best")
    errors = np.concatenate([run.error for _, run, _ in runs])
    errors = errors[np.isfinite(errors)]
    if errors.size:
        tail = (1.0 - ERROR_RANGE_SHARE) / 2.0
        low, high = np.quantile(errors, [tail, 1.0 - tail])
        margin = 0.15 * (high - low) + 1e-6
        bottom.set_ylim(low - margin, high + margin)
        outside = int(np.sum((errors < low - margin) | (errors > high + margin)))
        if outside:
            bottom.text(0.01, 0.03, f"{outside} samples beyond the range shown (largest "
                        f"|error| {np.abs(errors).max():.3g} deg)", transform=bottom.transAxes,
                        fontsize="small")
    bottom.set_ylabel("reference − position, deg")
    bottom.set_xlabel("time from the start of the playback phase, s")
    bottom.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.2))
    path = out / f"playback_joint{node}.png"
    figure.savefig(path, dpi=110)
    return path


def _gains_table(gains: dict[NodeId, dict[str, Any]]) -> str:
    rows: list[list[object]] = []
    for node, g in sorted(gains.items()):
        v = g.get("verification") or {}
        rows.append([node, g["kp"], g["ki"], g["kd"], g.get("setpoint_weight_p"),
                     g.get("derivative_filter", 0.0) * 1e3, g.get("loop_rate"),
                     v.get("overshoot_pct"), v.get("settling_time_s"), v.get("gain_margin_db"),
                     v.get("phase_margin_deg"),
                     None if not v else ("yes" if not v.get("failures") else "no")])
    return _tabulate(["joint", "kp V/deg", "ki V/(deg s)", "kd V s/deg", "beta", "Tf ms",
                      "loop Hz", "overshoot %", "ts 2% s", "GM dB", "PM deg", "meets spec"], rows)


def _block(text: str) -> str:
    return f"```\n{text}\n```"


def _figures(paths: list[Path]) -> list[str]:
    return [f"![{p.stem.replace('_', ' ')}]({p.name})" for p in paths]


#: Drive parameters the model of an identification step needs.
_STEP_PARAMETERS = ("voltage_limit", "counts_per_rev", "loop_rate")


def _identification_section(log: SessionLogFile, stages: list[Phase], out: Path) -> list[str]:
    steps = log.records("/identify/step")
    fits = {f["node_id"]: f for f in log.records("/identify/fit")}
    models, source = session_models(log)
    md = ["## Identification", ""]
    if steps:
        identify = next((p.start for p in stages if p.state == "IDENTIFY"), log.end)
        drives = _drive_parameters(log, identify)
        by_joint = {n: [s for s in steps if s["node_id"] == n]
                    for n in sorted({s["node_id"] for s in steps})}
        md += ["Every step response under the drive's P loop (angle from where the step "
               "started; dashed: the steps back).", ""]
        md += _figures([_plot_identification(n, s, out) for n, s in by_joint.items()])
        modelled = [n for n in by_joint if n in models
                    and all(k in drives.get(n, {}) for k in _STEP_PARAMETERS)]
        md += ["", "The identified model simulated through the same P loop over each "
               "recorded step (`armreg_embedded.fit.predict_step`, with the voltage limit, "
               "loop rate and encoder resolution the drive reported at start-up), and what "
               "it misses.", ""]
        md += _figures([_plot_model(n, by_joint[n], models[n], drives[n], out)
                        for n in modelled])
        if len(modelled) < len(by_joint):
            md += ["", f"No model figure for joint(s) {sorted(set(by_joint) - set(modelled))}: "
                   "no model, or the drive's parameter answers are not in the log."]
    else:
        md.append("No identification in this session.")
    return [*md, "", f"Models ({source}):", "", _block(models_table(
        {n: {**fits.get(n, {}), "model": model} for n, model in models.items()}))]


def _playback_section(log: SessionLogFile, stages: list[Phase], out: Path) -> list[str]:
    md = ["## Playback", ""]
    reports = list(log.messages(["/playback/report"]))
    if not reports:
        return [*md, "No playback in this session."]
    per_joint: dict[NodeId, list[tuple[str, _Tracking, dict[str, Any]]]] = {}
    for report in reports:
        # A report is logged at the end of its PLAYBACK phase, at the very time the next
        # one may begin: its phase is the last one that began before it.
        phase = [p for p in stages if p.state == "PLAYBACK" and p.start < report.log_time][-1]
        for joint in report.data["joints"]:
            per_joint.setdefault(joint["node_id"], []).append(
                (playback_label(report.data), _tracking(log, joint["node_id"], phase), joint))
    md += ["Tracking errors as the playback computed them (`/playback/report`: position "
           "against the reference at each feedback sample, route stage only; *vs taught*: "
           "against the taught route at the same point of the path), beside the paper's "
           "Table 2.", "", _block(tracking_table([r.data for r in reports])), "",
           "The figures show each whole PLAYBACK phase (approach, route, settling): the "
           "position and, below, the reference the drive was following at each feedback "
           "sample minus the position (`/playback/tracking`; an encoder count is 0.0035 deg "
           "on joints 1 and 2 of the paper's arm). Logs from before that topic existed show "
           "the last commanded set-point from `/joint/N/state` instead, which also carries "
           "speed × the frame's timing.", ""]
    return md + _figures([_plot_playback(n, r, out) for n, r in sorted(per_joint.items())])


def write_report(log: SessionLogFile, out: Path) -> Path:
    """Write a session's figures (PNG) and the ``report.md`` page that ties them together.

    Per joint: the identification steps, the identified model simulated over each of them,
    and the motion and error during the playbacks; tables of the models, the gains and the
    tracking errors beside the paper's. A section the session has no data for says so.

    Parameters
    ----------
    log : SessionLogFile
        The session log.
    out : Path
        Folder for the PNGs and report.md (created).

    Returns
    -------
    Path
        The report.md page.
    """
    out.mkdir(parents=True, exist_ok=True)
    meta = log.meta("armreg")
    stages = phases(log)
    gains, gain_source = session_gains(log)
    md = [f"# Session {meta.get('session', log.path.stem)}", "",
          f"Log `{log.path.name}`, started {meta.get('started', '–')} on "
          f"{meta.get('bus', '–')}; armreg {meta.get('software_version', '–')}, DBC sha256 "
          f"`{meta.get('dbc_sha256', '–')[:16]}…`; {(log.end - log.start) / 1e9:.1f} s of "
          "the session clock.", "", "## Phases", "",
          _block(_phases_table(log, stages)), "",
          *_identification_section(log, stages, out), "",
          "## Design", "", f"Gains ({gain_source}):", "", _block(_gains_table(gains)), "",
          *_playback_section(log, stages, out)]
    page = out / "report.md"
    page.write_text("\n".join(md) + "\n", encoding="utf-8")
    return page


# -- export ------------------------------------------------------------------------------------


def _flatten(record: dict[str, Any], prefix: str = "") -> tuple[dict[str, Any],
                                                                 dict[str, list[Any]]]:
    """Split a message into flat cells and its long lists (series).

    Nested objects become dotted columns, short lists (up to SHORT_LIST items, like a CAN
    payload) one column per item ``name[i]``; longer lists are returned apart as series.
    Booleans become 0 and 1, which plotting tools read as numbers.
    """
    cells: dict[str, Any] = {}
    series: dict[str, list[Any]] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            inner, inner_series = _flatten(value, f"{name}.")
            cells.update(inner)
            series.update(inner_series)
        elif isinstance(value, list) and len(value) > SHORT_LIST:
            series[name] = value
        elif isinstance(value, list):
            cells.update({f"{name}[{i}]": int(v) if isinstance(v, bool) else v
                          for i, v in enumerate(value) if not isinstance(v, dict | list)})
        else:
            cells[name] = int(value) if isinstance(value, bool) else value  # plottable
    return cells, series


def _series_rows(series: dict[str, list[Any]]) -> tuple[list[str], list[list[Any]]] | None:
    """Return the columns and rows of a message's equal-length numeric series, or None.

    A series of numbers is one column; a series of short number lists (a route's q) one
    column per item. Lists of objects (per-step estimates) are no series.
    """
    lengths = {len(v) for v in series.values()}
    if len(lengths) != 1:
        return None
    columns: list[str] = []
    parts: list[list[list[Any]]] = []
    for name, values in series.items():
        if all(isinstance(v, int | float) for v in values):
            columns.append(name)
            parts.append([[v] for v in values])
        elif all(isinstance(v, list) and all(isinstance(x, int | float) for x in v)
                 for v in values):
            columns += [f"{name}[{i}]" for i in range(len(values[0]))]
            parts.append(values)
    if not columns:
        return None
    return columns, [list(itertools.chain.from_iterable(p[i] for p in parts))
                     for i in range(lengths.pop())]


def _topic_file(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "root"


def _write_csv(path: Path, header: list[str], rows: Iterable[list[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        writer.writerows(rows)


class _TopicCsv:
    """One topic's CSV, written as its messages come, though later ones may bring new fields.

    Rows go to a body file with the columns known so far (new columns at the end); the
    header, known only at the end, is written before the body, each row padded to it.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.columns: dict[str, int] = {}
        self.rows = 0
        # Messages of a topic mostly share their fields: their cell positions are kept.
        self._layouts: dict[tuple[str, ...], list[int]] = {}
        self._body_path = path.with_name(path.name + ".part")
        self._body = open(self._body_path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._body)

    def add(self, row: dict[str, Any]) -> None:
        """Append one message's row (column name to value)."""
        fields = tuple(row)
        layout = self._layouts.get(fields)
        if layout is None:
            layout = [self.columns.setdefault(key, len(self.columns)) for key in fields]
            self._layouts[fields] = layout
        cells: list[Any] = [""] * (max(layout) + 1)
        for position, value in zip(layout, row.values(), strict=True):
            cells[position] = value
        self._writer.writerow(cells)
        self.rows += 1

    def finish(self) -> Path:
        """Write the CSV with its header and remove the body file; return its path."""
        self._body.close()
        width = len(self.columns)
        with open(self._body_path, newline="", encoding="utf-8") as body:
            _write_csv(self.path, list(self.columns),
                       (cells + [""] * (width - len(cells)) for cells in csv.reader(body)))
        self._body_path.unlink()
        return self.path


def export_csv(log: SessionLogFile, folder: Path) -> list[Path]:
    """Write one CSV per topic, and one per message for messages that carry series.

    Each topic's CSV has a row per message, in the order they were logged:
    ``log_time_ns``, ``publish_time_ns``, ``t_s`` (log time, s from the first message) and
    the message's flat fields (see :func:`_flatten`). Messages whose long lists are series
    of equal length (an identification step's t and y, a route's t and q) also get
    ``<topic>/<k>.csv``, k the message's index in its topic, named in the topic CSV's
    ``series`` column. Lists of objects (a fit's per-step estimates, a design's poles) are
    left to the JSON. The log is read once.

    Returns
    -------
    list of Path
        The files written.
    """
    folder.mkdir(parents=True, exist_ok=True)
    topics: dict[str, _TopicCsv] = {}
    written = []
    for message in log.messages(None, in_time_order=False):
        name = _topic_file(message.topic)
        if message.topic not in topics:
            topics[message.topic] = _TopicCsv(folder / f"{name}.csv")
        out = topics[message.topic]
        cells, series = _flatten(message.data)
        row = {"log_time_ns": message.log_time, "publish_time_ns": message.publish_time,
               "t_s": log.seconds(message.log_time), **cells}
        series_table = _series_rows(series) if series else None
        if series_table is not None:
            (folder / name).mkdir(exist_ok=True)
            path = folder / name / f"{out.rows:04d}.csv"
            _write_csv(path, *series_table)
            written.append(path)
            row["series"] = f"{name}/{path.name}"
        out.add(row)
    return [out.finish() for out in topics.values()] + written


def candump_line(publish_time: int, frame: dict[str, Any], channel: str) -> str:
    """Return one frame as a ``candump -L`` line: ``(seconds.micros) channel id#data``.

    The time is the frame's publish time: its own time stamp on the session clock plus the
    log's time origin (the same origin the log times use), rounded to the microsecond.
    """
    micros = (publish_time + 500) // 1000
    if frame["error"]:
        body = "20000080#"  # can-utils' error-frame id (CAN_ERR_FLAG | CAN_ERR_BUSERROR)
    else:
        ident = f"{frame['id']:08X}" if frame["extended"] else f"{frame['id']:03X}"
        body = f"{ident}#" + ("R" if frame["remote"] else bytes(frame["data"]).hex().upper())
    return f"({micros // 1_000_000}.{micros % 1_000_000:06d}) {channel} {body}"


def export_candump(log: SessionLogFile, path: Path, channel: str = "can0") -> int:
    """Write the raw frames of ``/can/rx`` and ``/can/tx`` as a candump log, sorted by time.

    Returns
    -------
    int
        Frames written.
    """
    # Lines, not decoded frames, are held for the sort: a tenth of the memory.
    lines = sorted(((m.publish_time, candump_line(m.publish_time, m.data, channel))
                    for m in log.messages(["/can/rx", "/can/tx"], in_time_order=False)),
                   key=lambda item: item[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="ascii") as stream:
        stream.writelines(line + "\n" for _, line in lines)
    return len(lines)


# -- compare -----------------------------------------------------------------------------------


def _difference(a: Any, b: Any) -> str:
    """Return B against A in %, or – when either is missing or A is 0."""
    if not isinstance(a, int | float) or not isinstance(b, int | float) or a == 0:
        return "–"
    return f"{100.0 * (b - a) / abs(a):+.1f}"


def _tracking_values(log: SessionLogFile) -> dict[str, dict[NodeId, dict[str, Any]]]:
    """Return the last playback report of each kind of playback, per joint."""
    return {playback_label(r): {j["node_id"]: j for j in r["joints"]}
            for r in log.records("/playback/report")}


def compare_text(a: SessionLogFile, b: SessionLogFile) -> str:
    """Put two sessions' models, gains and tracking errors side by side, B against A in %."""
    rows: list[list[object]] = []
    pairs = [(session_models(a)[0], session_models(b)[0], ("K", "a", "coulomb"), "model"),
             (session_gains(a)[0], session_gains(b)[0], ("kp", "ki", "kd"), "gains")]
    tracking_a, tracking_b = _tracking_values(a), _tracking_values(b)
    for label in dict.fromkeys([*tracking_a, *tracking_b]):
        pairs.append((tracking_a.get(label, {}), tracking_b.get(label, {}),
                      ("rms_deg", "max_err_deg", "rms_taught_deg"), f"playback {label}"))
    for left, right, keys, what in pairs:
        for node in sorted({*left, *right}):
            for key in keys:
                x, y = left.get(node, {}).get(key), right.get(node, {}).get(key)
                rows.append([what, node, key, x, y, _difference(x, y)])
    names = [f"A {a.meta('armreg').get('session', a.path.name)}",
             f"B {b.meta('armreg').get('session', b.path.name)}"]
    return _tabulate(["what", "joint", "quantity", *names, "B vs A %"], rows)
