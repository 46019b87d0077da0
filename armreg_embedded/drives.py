"""Drive clients: the host's view of each drive, learnt from CAN frames, one cycle for all.

A :class:`DriveClient` builds frames for its drive without I/O and digests the frames its
drive sends. :class:`DriveGroup` owns the bus: it polls, dispatches, sends the heartbeat and
the streamed set-points once per cycle, and offers the few blocking steps of start-up
(discovery, parameter download with read-back, power-state changes) that run the cycle until
the drives answer.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import can

from armreg_embedded.connection import Connection
from dbc import protocol
from dbc.errors import ArmregError
from dbc.protocol import (
    DriveCommand,
    DriveMode,
    FaultCode,
    Frame,
    FrameBuilder,
    FrameChecker,
    ParamError,
    ParamOperation,
    PowerState,
    Rejection,
)
from dbc.typechecking import NodeId

#: A drive whose status has not been seen for this many status periods is missing.
MISSED_HEARTBEATS = 3

#: How long start-up steps wait for the drives to answer, s.
ANSWER_TIMEOUT = 0.5


#: Time one 8-byte frame takes on the wire at the DBC bitrate (worst-case stuffing), s.
FRAME_TIME = protocol.frame_bits(8) / protocol.bitrate()


#: Frames closer than this to back-to-back count as one burst (time-stamp resolution), s.
BURST_GAP = 5e-6

#: The host cycle runs this long after the drives' feedback ticks, s, so that its own frames
#: and the drives' feedback (three FEEDBACK and at times three STATUS frames, 0.81 ms) never
#: wait for each other on the bus; the host's burst (0.54 ms) ends before the next feedback.
CYCLE_PHASE = 0.0009


def first_tick_after(sent_at: float, tick_seen: float, loop_hz: float) -> float:
    """Return when a drive first acts on a frame the host sent at ``sent_at``, s.

    The drive acts at its first control tick after the frame arrives (one frame time after
    it was sent); its ticks fall every loop period from ``tick_seen``, a feedback sample time.
    """
    period = 1.0 / loop_hz
    return tick_seen + math.ceil((sent_at + FRAME_TIME - tick_seen) / period) * period


class DriveError(ArmregError, RuntimeError):
    """A drive did not answer, answered with an error, or does not speak our protocol."""


@dataclass(frozen=True)
class Feedback:
    """One cyclic feedback frame of a drive.

    Attributes
    ----------
    t : float
        Reception time, s.
    sampled : float
        When the drive took the sample, s: where the burst of frames it arrived in began on
        the bus (drives send their feedback together, each waits for the ones before it).
    position : float
        Joint angle at encoder resolution, deg.
    velocity : float
        Drive's velocity estimate, deg/s.
    voltage : float
        Applied voltage, V.
    saturated : bool
        Output at its voltage limit.
    """

    t: float
    sampled: float
    position: float
    velocity: float
    voltage: float
    saturated: bool


@dataclass(frozen=True)
class SetPoint:
    """A set-point for one drive: position with velocity and voltage feed-forward."""

    position: float
    velocity: float = 0.0
    voltage: float = 0.0


@dataclass
class _ParamAnswer:
    error: ParamError
    value: float


@dataclass
class DriveClient:
    """The host's view of one drive.

    Parameters
    ----------
    node_id : int
        The drive's node id.
    """

    node_id: NodeId
    state: PowerState | None = None
    mode: DriveMode | None = None
    fault: FaultCode = FaultCode.NONE
    rejected_by_drive: int = 0
    last_status: float | None = None
    feedback: Feedback | None = None
    version: dict[str, int] | None = None
    setpoint: SetPoint | None = None
    answers: dict[int, _ParamAnswer] = field(default_factory=dict)

    def digest(self, frame: Frame, burst_start: float) -> Feedback | None:
        """Take in a frame from this drive; return it as Feedback if it was one."""
        s = frame.signals
        if frame.kind == "FEEDBACK":
            self.feedback = Feedback(frame.timestamp, burst_start, s["position"],
                                     s["velocity"], s["voltage"], bool(s["saturated"]))
            return self.feedback
        if frame.kind == "STATUS":
            self.state = PowerState(int(s["power_state"]))
            self.mode = DriveMode(int(s["mode"]))
            self.fault = FaultCode(int(s["fault_code"]))
            self.rejected_by_drive = int(s["rejected_frames"])
            self.last_status = frame.timestamp
        elif frame.kind == "VERSION":
            self.version = {k: int(v) for k, v in s.items()}
        elif frame.kind == "PARAM_RESPONSE":
            self.answers[int(s["param_id"])] = _ParamAnswer(ParamError(int(s["error"])),
                                                            s["value"])
        return None


_PARAM_IDS = {name: pid for pid, name in protocol.value_table("PARAM_REQUEST", "param_id").items()}


def param_id(name: str) -> int:
    """Return the DBC id of a drive parameter.

    Raises
    ------
    DriveError
        If the DBC names no such parameter.
    """
    try:
        return _PARAM_IDS[name]
    except KeyError:
        raise DriveError(f"no drive parameter {name!r}") from None


def as_float32(value: float) -> float:
    """Return a value as the drive stores it (IEEE-754 single precision)."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


class DriveGroup:
    """All drives on one bus, served by one cycle.

    Parameters
    ----------
    connection : Connection
        Bus and clock.
    nodes : iterable of int
        Node ids of the drives (the DBC's when None).
    host_state : callable
        Returns the supervisor state value the heartbeat carries.
    """

    def __init__(self, connection: Connection, nodes: Iterable[NodeId] | None = None,
                 host_state: Callable[[], int] = lambda: 0) -> None:
        self.connection = connection
        self.bus = connection.bus
        self.clock = connection.clock
        self.nodes = tuple(nodes) if nodes is not None else protocol.drive_nodes()
        self.clients = {n: DriveClient(n) for n in self.nodes}
        self.host_state = host_state
        self.streaming = False
        self.cycle_period = protocol.cycle_time("SETPOINT", self.nodes[0]) or 0.002
        self.frame_hooks: list[Callable[[can.Message, bool], None]] = []
        self.feedback_hooks: list[Callable[[NodeId, Feedback], None]] = []
        self.rejections: list[Rejection] = []
        self._builder = FrameBuilder()
        self._checker = FrameChecker(
            protocol.frame_ids(self.nodes, [f"DRIVE{n}" for n in self.nodes]))
        self._heartbeat_period = protocol.cycle_time("HOST_HEARTBEAT") or 0.05
        self._status_period = protocol.cycle_time("STATUS", self.nodes[0]) or 0.05
        self._next_heartbeat = 0.0
        self._last_rx = -1.0
        self._burst_start = 0.0

    # -- frames ------------------------------------------------------------------------------

    def send(self, msg: can.Message) -> None:
        """Send one frame (and show it to the frame hooks)."""
        msg.timestamp = self.clock.now()
        self.bus.send(msg)
        for hook in self.frame_hooks:
            hook(msg, True)

    def build(self, kind: str, node: NodeId | None, **signals: float) -> can.Message:
        """Build a host frame without sending it."""
        return self._builder.build(kind, node, self.clock.now(), **signals)

    def poll(self) -> None:
        """Take in every frame received so far."""
        while (msg := self.bus.recv(0.0)) is not None:
            msg.timestamp = self.clock.from_bus(msg.timestamp)
            for hook in self.frame_hooks:
                hook(msg, False)
            start = msg.timestamp - FRAME_TIME
            if abs(start - self._last_rx) > BURST_GAP:
                self._burst_start = start
            self._last_rx = msg.timestamp
            result = self._checker.check(msg)
            if isinstance(result, Rejection):
                self.rejections.append(result)
            elif isinstance(result, Frame) and result.node_id in self.clients:
                feedback = self.clients[result.node_id].digest(result, self._burst_start)
                if feedback is not None:
                    for feedback_hook in self.feedback_hooks:
                        feedback_hook(result.node_id, feedback)

    def transmit(self) -> None:
        """Send the heartbeat when due and, if streaming, the set-points of all drives."""
        now = self.clock.now()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self._heartbeat_period
            self.send(self.build("HOST_HEARTBEAT", None, host_state=self.host_state()))
        if self.streaming:
            for client in self.clients.values():
                if client.setpoint is not None:
                    self.send(self.setpoint_frame(client.node_id, client.setpoint))

    def setpoint_frame(self, node: NodeId, setpoint: SetPoint) -> can.Message:
        """Build a set-point frame, clamped to what the DBC can carry."""
        return self.build("SETPOINT", node, position=setpoint.position,
                          velocity=protocol.within_range("SETPOINT", "velocity",
                                                         setpoint.velocity),
                          voltage=protocol.within_range("SETPOINT", "voltage",
                                                        setpoint.voltage))

    def command(self, node: NodeId, command: DriveCommand,
                mode: DriveMode = DriveMode.NONE) -> None:
        """Send a power-state command (and mode) to one drive."""
        self.send(self.build("COMMAND", node, command=command, mode=mode))

    def estop(self) -> None:
        """Broadcast the E-stop."""
        self.send(self.build("ESTOP", None, source=0))

    # -- running the cycle -------------------------------------------------------------------

    def run_for(self, seconds: float) -> None:
        """Run the cycle for a while (in virtual time: as fast as the simulator goes)."""
        self.run_until(lambda: False, seconds, None)

    def run_until(self, done: Callable[[], bool], timeout: float, what: str | None) -> None:
        """Run the cycle until ``done()`` or the timeout.

        Raises
        ------
        DriveError
            On timeout when ``what`` names what was awaited.
        """
        end = self.clock.now() + timeout
        while True:
            self.poll()
            if done():
                return
            self.transmit()  # what done() decided goes out in the same cycle
            now = self.clock.now()
            if now >= end:
                if what is None:
                    return
                raise DriveError(f"timed out after {timeout:g} s waiting for {what}")
            self.clock.wait_until(min(self._next_cycle_after(now), end))

    def _next_cycle_after(self, now: float) -> float:
        # Cycles fall CYCLE_PHASE after the drives' last feedback burst, every cycle period.
        anchor = self._burst_start + CYCLE_PHASE
        return anchor + math.ceil((now + 1e-9 - anchor) / self.cycle_period) * self.cycle_period

    # -- start-up ----------------------------------------------------------------------------

    def discover(self) -> None:
        """Ask every drive for its version and check it speaks this protocol and DBC.

        Raises
        ------
        DriveError
            Naming the drives that did not answer or answered with another protocol.
        """
        for node in self.nodes:
            self.clients[node].version = None
            self.command(node, DriveCommand.REPORT_VERSION)
        try:
            self.run_until(lambda: all(c.version for c in self.clients.values()),
                           ANSWER_TIMEOUT, "VERSION")
        except DriveError:
            missing = [n for n, c in self.clients.items() if c.version is None]
            raise DriveError(f"no answer from drive(s) {missing} on "
                             f"{self.connection.description}") from None
        for node, client in self.clients.items():
            version = client.version or {}
            if version["protocol_version"] != protocol.protocol_version():
                raise DriveError(f"drive {node} speaks protocol {version['protocol_version']}, "
                                 f"this host {protocol.protocol_version()}")
            if version["dbc_hash"] != protocol.dbc_hash32():
                raise DriveError(f"drive {node} was built from another DBC "
                                 f"(hash {version['dbc_hash']:08x}, ours "
                                 f"{protocol.dbc_hash32():08x})")
        self.run_until(lambda: all(c.state is not None for c in self.clients.values()),
                       2 * self._status_period + ANSWER_TIMEOUT, "STATUS")

    def write_params(self, node: NodeId, values: dict[str, float]) -> None:
        """Write parameters to one drive and verify each by reading it back.

        Raises
        ------
        DriveError
            If the drive refuses a write (with its error code) or reads back another value.
        """
        for name, value in values.items():
            self._request(node, name, ParamOperation.WRITE, value)
            stored = self._request(node, name, ParamOperation.READ, 0.0)
            if not math.isclose(stored, as_float32(value), rel_tol=1e-7, abs_tol=1e-12):
                raise DriveError(f"drive {node} reads back {name} = {stored:g}, "
                                 f"wrote {value:g}")

    def read_param(self, node: NodeId, name: str) -> float:
        """Read one parameter from a drive."""
        return self._request(node, name, ParamOperation.READ, 0.0)

    def _request(self, node: NodeId, name: str, operation: ParamOperation,
                 value: float) -> float:
        client, pid = self.clients[node], param_id(name)
        client.answers.pop(pid, None)
        self.send(self.build("PARAM_REQUEST", node, param_id=pid, operation=operation,
                             value=value))
        self.run_until(lambda: pid in client.answers, ANSWER_TIMEOUT,
                       f"drive {node} to answer {operation.name} {name}")
        answer = client.answers[pid]
        if answer.error is not ParamError.OK:
            raise DriveError(f"drive {node} refused {operation.name} {name}"
                             f"{f' = {value:g}' if operation is ParamOperation.WRITE else ''}: "
                             f"{answer.error.name}")
        return answer.value

    def bring_to(self, nodes: Iterable[NodeId], state: PowerState,
                 mode: DriveMode = DriveMode.NONE) -> None:
        """Command drives to DISABLED, READY or ENABLED (in a mode) and wait until they are.

        Raises
        ------
        DriveError
            If a drive is faulted or does not reach the state.
        """
        nodes = tuple(nodes)
        route = {PowerState.DISABLED: [DriveCommand.DISABLE],
                 PowerState.READY: [DriveCommand.SHUTDOWN],
                 PowerState.ENABLED: [DriveCommand.SHUTDOWN, DriveCommand.ENABLE]}[state]
        for node in nodes:
            client = self.clients[node]
            client.setpoint = None  # a drive being enabled takes its own position as set-point
            if client.state is PowerState.FAULT:
                raise DriveError(f"drive {node} is in FAULT ({client.fault.name})")
            if client.state is state and mode in (DriveMode.NONE, client.mode):
                continue
            for command in route:
                if (state is PowerState.ENABLED and client.state is PowerState.ENABLED
                        and command is DriveCommand.SHUTDOWN):
                    continue  # already on: a mode change alone
                self.command(node, command, mode)
        self.run_until(
            lambda: all(self.clients[n].state is state
                        and mode in (DriveMode.NONE, self.clients[n].mode) for n in nodes),
            ANSWER_TIMEOUT + 2 * self._status_period,
            f"drive(s) {list(nodes)} to reach {state.name}")

    # -- health ------------------------------------------------------------------------------

    def health_problem(self) -> str | None:
        """Return why the drives are not healthy (a fault, missed heartbeats), or None."""
        now = self.clock.now()
        for node, client in self.clients.items():
            if client.fault is not FaultCode.NONE or client.state is PowerState.FAULT:
                return f"drive {node} fault {client.fault.name}"
            if client.last_status is not None and (
                    now - client.last_status > MISSED_HEARTBEATS * self._status_period):
                return (f"drive {node} missed {MISSED_HEARTBEATS} heartbeats "
                        f"(last status {now - client.last_status:.3f} s ago)")
        return None
