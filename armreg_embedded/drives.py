"""The drives on one bus: the blocking steps that run the host cycle until the drives answer.

:class:`DriveGroup` owns the :class:`~armreg_embedded.cycle.HostCycle` and offers what runs
it until something holds: discovery, parameter download with read-back, power-state changes,
any wait (:meth:`DriveGroup.run_until`), and the drives' health.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from armreg_embedded.connection import Connection
from armreg_embedded.cycle import HostCycle
from dbc import protocol
from dbc.errors import ArmregError
from dbc.protocol import (
    DriveCommand,
    DriveMode,
    FaultCode,
    ParamError,
    ParamOperation,
    PowerState,
    as_float32,
)
from dbc.timing import period
from dbc.typechecking import NodeId, Seconds

#: A drive whose status has not been seen for this many status periods is missing.
MISSED_HEARTBEATS = 3

#: How long start-up steps wait for the drives to answer, s.
ANSWER_TIMEOUT = 0.5


class DriveError(ArmregError, RuntimeError):
    """A drive did not answer, answered with an error, or does not speak our protocol."""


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
        self.clock = connection.clock
        self.nodes = tuple(nodes) if nodes is not None else protocol.drive_nodes()
        self.cycle = HostCycle(connection.bus, self.clock, self.nodes, host_state)
        self.clients = self.cycle.clients
        self._status_period = period("STATUS", self.nodes[0])

    # -- frames ------------------------------------------------------------------------------

    def command(self, node: NodeId, command: DriveCommand,
                mode: DriveMode = DriveMode.NONE) -> None:
        """Send a power-state command (and mode) to one drive."""
        self.cycle.send(self.cycle.build("COMMAND", node, command=command, mode=mode))

    def estop(self) -> None:
        """Broadcast the E-stop now."""
        self.cycle.send_estop()

    # -- running the cycle -------------------------------------------------------------------

    def run_for(self, seconds: float) -> None:
        """Run the cycle for a while (in virtual time: as fast as the simulator goes)."""
        self.run_until(lambda now: False, seconds, None)

    def run_until(self, done: Callable[[Seconds], bool], timeout: float,
                  what: str | None) -> None:
        """Run the host cycle until ``done(now)`` or the timeout.

        Raises
        ------
        DriveError
            On timeout when ``what`` names what was awaited.
        """
        end = self.clock.now() + timeout
        cycle = self.cycle
        while not cycle.once(done):
            now = self.clock.now()
            if now >= end:
                if what is None:
                    return
                raise DriveError(f"timed out after {timeout:g} s waiting for {what}")
            self.clock.wait_until(min(cycle.next_cycle_after(now), end))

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
            self.run_until(lambda now: all(c.version for c in self.clients.values()),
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
        self.run_until(lambda now: all(c.state is not None for c in self.clients.values()),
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
        self.cycle.send(self.cycle.build("PARAM_REQUEST", node, param_id=pid,
                                         operation=operation, value=value))
        self.run_until(lambda now: pid in client.answers, ANSWER_TIMEOUT,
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
        self.cycle.release(nodes)  # a drive being enabled takes its own position as set-point
        route = {PowerState.DISABLED: [DriveCommand.DISABLE],
                 PowerState.READY: [DriveCommand.SHUTDOWN],
                 PowerState.ENABLED: [DriveCommand.SHUTDOWN, DriveCommand.ENABLE]}[state]
        for node in nodes:
            client = self.clients[node]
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
            lambda now: all(self.clients[n].state is state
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
