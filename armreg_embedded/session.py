"""A supervisor session: drives, state machine, profile and session log on one connection.

The session owns the host loop. Each phase is a tick-based object stepped once per cycle by
:meth:`Session.run`, which also watches the drives' health (a fault or three missed
heartbeats sends the supervisor to FAULT and stops the phase) and logs what happens.
"""

from __future__ import annotations

import datetime
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import can
import control
import numpy as np

from armreg_embedded.connection import Connection
from armreg_embedded.design import (
    PAPER_EQ9_GAINS,
    DesignError,
    DesignSpec,
    PidDesign,
    PidGains,
    design_pid,
    verify_pid,
)
from armreg_embedded.drives import (
    DriveError,
    DriveGroup,
    Feedback,
    SetPoint,
    first_tick_after,
)
from armreg_embedded.fit import FitResult
from armreg_embedded.identify import (
    Identification,
    IdentificationError,
    JointLimits,
    JointPlan,
    RecordedStep,
    paper_plan,
)
from armreg_embedded.playback import (
    PATH_TOLERANCE,
    FeedforwardModel,
    JointReport,
    Playback,
    PlaybackError,
    PlaybackLimits,
    approach,
    prepare,
)
from armreg_embedded.profile import GAIN_KEYS, Profile
from armreg_embedded.route import Route, RouteStore, check_name
from armreg_embedded.salvage import salvage_leftovers
from armreg_embedded.session_log import (
    DESIGN,
    IDENTIFICATION_FIT,
    IDENTIFICATION_STEP,
    PLAYBACK_REPORT,
    ROUTE,
    STEP_TEST,
    TRACKING_SAMPLE,
    SessionLog,
)
from armreg_embedded.supervisor import StateChange, Supervisor, SupervisorState
from armreg_embedded.teach import STILL_BAND, STILL_TIME, Jogger, RouteRecorder
from dbc.errors import ArmregError
from dbc.protocol import DriveCommand, DriveMode, FaultCode, PowerState
from dbc.typechecking import NodeId

#: Longest a whole phase may run, s of session time.
PHASE_TIMEOUT = 3600.0

#: Set-point weights during playback: the whole PID on the error.
TRACKING_WEIGHTS = {"setpoint_weight_p": 1.0, "setpoint_weight_d": 1.0}

#: Share of the supply a playback may plan to use for speed and acceleration; the rest is
#: the feedback's to correct with.
PLAYBACK_VOLTAGE_SHARE = 0.5


class PhaseError(ArmregError, RuntimeError):
    """A phase stopped before its end (drive fault, missed heartbeats, E-stop)."""


@dataclass(frozen=True)
class DataPaths:
    """Where a session keeps its files.

    Attributes
    ----------
    profile : Path
        Profile file (models and gains).
    routes : Path
        Route store folder.
    logs : Path
        Session log folder.
    """

    profile: Path
    routes: Path
    logs: Path

    @classmethod
    def under(cls, root: Path, logs: Path | None = None) -> DataPaths:
        """Return the standard layout below a data folder."""
        return cls(root / "profile.json", root / "routes", logs or root / "sessions")


@dataclass(frozen=True)
class StepCheck:
    """A step measured on the arm under the downloaded gains.

    Attributes
    ----------
    node_id : int
        The joint.
    amplitude_deg : float
        Step size, deg.
    overshoot_pct : float
        Overshoot, % of the step.
    settling_time_s : float
        2 % settling time, s.
    peak_volts : float
        Largest |applied voltage|, V.
    saturated_s : float
        Time the output spent at its limit, s.
    t, y, u : list of float
        Time from the step, s; angle from the start, deg; applied voltage, V.
    """

    node_id: NodeId
    amplitude_deg: float
    overshoot_pct: float
    settling_time_s: float
    peak_volts: float
    saturated_s: float
    t: list[float]
    y: list[float]
    u: list[float]

    @classmethod
    def measure(cls, node: NodeId, amplitude: float, start: float, t0: float,
                samples: list[Feedback]) -> StepCheck:
        """Compute the figures from feedback samples of the step."""
        t = np.array([f.sampled - t0 for f in samples])
        y = np.array([f.position - start for f in samples])
        u = np.array([f.voltage for f in samples])
        info = control.step_info(y / amplitude, T=t, yfinal=1.0, SettlingTimeThreshold=0.02)
        period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        return cls(node, amplitude, float(info["Overshoot"]), float(info["SettlingTime"]),
                   float(np.max(np.abs(u))), period * sum(f.saturated for f in samples),
                   t.tolist(), y.tolist(), u.tolist())


@dataclass(frozen=True)
class JogMove:
    """One jog of a teach by jogging: a joint, a direction (+1/-1), for how long, s."""

    node_id: NodeId
    direction: int
    seconds: float


@dataclass
class PlaybackResult:
    """The outcome of one playback."""

    route: str
    override: float
    feedforward: bool
    time_scale: float
    joints: list[JointReport]
    run: Playback

    def record(self) -> dict[str, Any]:
        """Return the result as a JSON-ready record."""
        return {"route": self.route, "override": self.override,
                "feedforward": self.feedforward, "time_scale": self.time_scale,
                "joints": [vars_of(j) for j in self.joints]}


class Session:
    """One supervisor session.

    Parameters
    ----------
    connection : Connection
        Bus and clock.
    paths : DataPaths
        Profile, route store and log folder.
    say : callable
        Where one-line progress messages go (the CLI prints them).
    """

    def __init__(self, connection: Connection, paths: DataPaths,
                 say: Callable[[str], None] = lambda text: None) -> None:
        self.connection = connection
        self.clock = connection.clock
        self.paths = paths
        self.say = say
        for salvaged in salvage_leftovers(paths.logs, warn=say):
            say(f"salvaged the log of an interrupted session: {salvaged}")
        self.log = SessionLog(paths.logs, connection.description)
        self.profile = Profile.load_or_empty(paths.profile)
        self.log.profile(self.profile.to_json())
        self.supervisor = Supervisor(self, self.clock.now, self._on_change)
        self.drives = DriveGroup(connection, host_state=lambda: int(self.supervisor.state))
        self.drives.frame_hooks.append(self._log_frame)
        self.drives.feedback_hooks.append(self._log_joint)
        self.verified_gains: set[NodeId] = set()
        self.routes = RouteStore(paths.routes)
        self.route: Route | None = None
        self.discovered = False
        self._limits: dict[NodeId, JointLimits] = {}
        self._pending_setpoints: dict[NodeId, SetPoint] = {}
        self._closed = False
        self._tracking_hook: Callable[[NodeId, Feedback], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Find the drives and check their protocol; read what identification needs."""
        self.drives.discover()
        for node in self.drives.nodes:
            read = self.drives.read_param
            self._limits[node] = JointLimits(
                quantum_deg=360.0 / read(node, "counts_per_rev"),
                v_max=read(node, "voltage_limit"), loop_hz=read(node, "loop_rate"),
                min_deg=read(node, "position_min"), max_deg=read(node, "position_max"))
        self.discovered = True
        self.log.metadata("drives", {
            f"drive{n}": json.dumps(c.version, sort_keys=True) for n, c in
            self.drives.clients.items()})
        self.note("info", f"drives {list(self.drives.nodes)} found on "
                          f"{self.connection.description}")

    def close(self) -> Path:
        """Leave the drives disabled, finish the log (idempotent); return the log's path."""
        if self._closed:
            return self.log.path
        self._closed = True
        self._note_rejections()
        try:
            if self.discovered and self.drives.health_problem() is None:
                self.drives.bring_to(self.drives.nodes, PowerState.DISABLED)
        except DriveError as exc:
            self.note("warning", f"could not disable the drives: {exc}")
        return self.log.close()

    def _note_rejections(self) -> None:
        """Log the frames either side refused during the session (bad CRC, counter, …)."""
        by_drive = {n: c.rejected_by_drive for n, c in self.drives.clients.items()
                    if c.rejected_by_drive}
        if self.drives.rejections:
            reasons = sorted({r.reason.name for r in self.drives.rejections})
            self.note("warning", f"the host rejected {len(self.drives.rejections)} frame(s): "
                                 f"{', '.join(reasons)}")
        if by_drive:
            self.note("warning", f"drives rejected host frames: {by_drive}")

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def note(self, level: str, text: str) -> None:
        """Log a line and tell the operator."""
        self.log.line(self.clock.now(), level, text)
        self.say(text)

    # -- supervisor facts --------------------------------------------------------------------

    def models_missing(self) -> str | None:
        """Return which joints have no identified model, or None."""
        missing = [n for n in self.drives.nodes if self.profile.model(n) is None]
        return f"no identified model for joint(s) {missing}" if missing else None

    def drives_not_ready(self) -> str | None:
        """Return why the drives cannot move now, or None."""
        if not self.discovered:
            return "drives not discovered yet"
        return self.drives.health_problem()

    def gains_not_verified(self) -> str | None:
        """Return which joints lack gains downloaded and read back this session, or None."""
        missing = [n for n in self.drives.nodes if n not in self.verified_gains]
        return f"no verified gains on drive(s) {missing}" if missing else None

    def route_missing(self) -> str | None:
        """Return why there is no route to play back, or None."""
        return None if self.route is not None else "no route taught or selected"

    def drives_faulted(self) -> str | None:
        """Return which drive still has a fault, or None."""
        return self.drives.health_problem()

    # -- the loop ----------------------------------------------------------------------------

    def run(self, step: Callable[[float], bool], timeout: float = PHASE_TIMEOUT) -> None:
        """Run the host cycle until ``step(now)`` returns True.

        Raises
        ------
        PhaseError
            When the drives become unhealthy; the supervisor is then in FAULT.
        """
        def cycle_done() -> bool:
            problem = self.drives.health_problem()
            if problem is not None:
                self._react(problem)
                raise PhaseError(problem)
            finished = step(self.clock.now())
            self._send_changed_setpoints()
            return finished

        self.drives.run_until(cycle_done, timeout, f"{self.supervisor.state.name} to finish")

    def _react(self, problem: str) -> None:
        """Take the supervisor to ESTOP (an E-stop seen by a drive) or FAULT."""
        estopped = [n for n, c in self.drives.clients.items() if c.fault is FaultCode.ESTOP]
        if estopped:
            self.supervisor.estop(f"E-stop reported by drive(s) {estopped}")
        else:
            self.supervisor.fault(problem)
        self.note("error", f"{problem}: stopping")

    def estop(self, reason: str) -> None:
        """Broadcast the E-stop: every drive stops under control and latches the fault."""
        self.drives.estop()
        self.supervisor.estop(reason)
        self.note("error", f"E-stop: {reason}")
        self.drives.run_for(0.3)

    def reset(self, reason: str) -> None:
        """Reset the drives' latched faults and, once none is left, return to IDLE.

        Raises
        ------
        TransitionRefused
            If a drive still reports a fault (the supervisor stays where it is).
        """
        for node in self.drives.nodes:
            self.drives.command(node, DriveCommand.FAULT_RESET)
        self.drives.run_until(lambda: self.drives.health_problem() is None, 0.5, None)
        self.supervisor.reset(reason)

    def _send_changed_setpoints(self) -> None:
        if self.drives.streaming:
            return  # the cycle sends them all
        for node, setpoint in self._pending_setpoints.items():
            client = self.drives.clients[node]
            if client.setpoint != setpoint:
                client.setpoint = setpoint
                self.drives.send(self.drives.setpoint_frame(node, setpoint))

    # -- IDENTIFY ----------------------------------------------------------------------------

    def identify(self, plans: Iterable[JointPlan] | None = None,
                 sequential: bool = True) -> dict[NodeId, FitResult]:
        """Run the identification and store the models in the profile.

        Sequential (the paper's way) steps one joint at a time while the drives of the other
        planned joints hold theirs where they were, under their P loops; otherwise every
        joint steps at once, each under its own drive's loop (faster, but on an arm whose
        joints couple each response then carries the others' reaction torques).

        Raises
        ------
        IdentificationError
            If a fit is refused; the profile is left as it was.
        PhaseError
            If a drive fails during the run; the profile is left as it was.
        """
        plans = tuple(plans) if plans is not None else paper_plan(self.drives.nodes)
        self.supervisor.identify(f"identify joints {[p.node_id for p in plans]}")
        for plan in plans:
            self.drives.write_params(plan.node_id, {
                "kp": plan.p_gain, "ki": 0.0, "kd": 0.0, "setpoint_weight_p": 1.0,
                "setpoint_weight_d": 0.0, "derivative_filter": 0.0})
        nodes = [p.node_id for p in plans]
        self.drives.bring_to(nodes, PowerState.ENABLED, DriveMode.POSITION)
        self.verified_gains.difference_update(nodes)
        start = {n: self.position(n) for n in nodes}
        hold = {n: SetPoint(angle) for n, angle in start.items()}
        groups = [(p,) for p in plans] if sequential else [plans]
        results: dict[NodeId, FitResult] = {}
        for group in groups:
            if sequential and any(p.hold_gain is not None for p in plans):
                for plan in plans:  # the stepping joint on its P gain, the others held
                    self.drives.write_params(plan.node_id, {
                        "kp": plan.p_gain if plan is group[0] else plan.holding_gain})
            run = Identification(group, {n: self._limits[n] for n in nodes}, start,
                                 self.clock.now())
            self.drives.feedback_hooks.append(run.observe)
            try:
                self.run(partial(self._identify_step, run, hold=hold))
            except IdentificationError as exc:
                self.supervisor.finish(f"identification failed: {exc}")
                raise
            finally:
                self.drives.feedback_hooks.remove(run.observe)
                self._pending_setpoints = {}
            results.update(run.fit())
        self.drives.bring_to(nodes, PowerState.READY)
        for node, result in results.items():
            self.log.record("/identify/fit", IDENTIFICATION_FIT, self.clock.now(),
                            {"node_id": node, **fit_record(result)})
        refused = {n: r.refusal for n, r in results.items() if r.refusal is not None}
        if refused:
            reason = "; ".join(f"joint {n}: {why}" for n, why in refused.items())
            self.supervisor.finish(f"identification refused: {reason}")
            raise IdentificationError(f"identification refused: {reason}")
        profile = self.profile
        for node, result in results.items():
            profile = profile.with_model(node, {**model_values(result), "provenance": {
                "session": self.log.session_id, "date": _today(),
                "worst_nrmse_pct": result.worst_nrmse_pct, "steps": len(result.per_step),
                "stepping": "sequential" if sequential else "simultaneous",
                "plan": next(vars_of(p) for p in plans if p.node_id == node)}})
        profile.save(self.paths.profile)
        self.profile = profile
        self.log.profile(profile.to_json())
        self.supervisor.finish("identification done, models stored")
        return results

    def _identify_step(self, run: Identification, now: float,
                       hold: dict[NodeId, SetPoint]) -> bool:
        for step in run.step(now):
            self._log_step(step, now)
        self._pending_setpoints = {**hold, **run.setpoints()}
        return run.done

    def _log_step(self, step: RecordedStep, now: float) -> None:
        r = step.response
        self.log.record("/identify/step", IDENTIFICATION_STEP, now, {
                            "node_id": step.node_id, "index": step.index,
                            "start_setpoint_deg": step.start_setpoint,
                            "setpoint_deg": step.setpoint, "start_angle_deg": step.start_angle,
                            "step_deg": r.step_deg, "p_gain": r.p_gain,
                            "t": r.t.tolist(), "y": r.y.tolist()})

    def position(self, node: NodeId) -> float:
        """Return where a joint is, by its last feedback, deg."""
        feedback = self.drives.clients[node].feedback
        if feedback is None:
            raise DriveError(f"no feedback from drive {node}")
        return feedback.position

    # -- DESIGN ------------------------------------------------------------------------------

    def design(self, spec: DesignSpec | None = None,
               paper_gains: bool = False) -> dict[NodeId, PidDesign]:
        """Design (or take the paper's eq. 9) gains, verify, download and read them back.

        Raises
        ------
        DesignError
            If a design is impossible or fails its verification; nothing is downloaded.
        """
        spec = spec or DesignSpec()
        source = "paper eq. 9" if paper_gains else "pole placement"
        self.supervisor.design(f"{source} gains, POT {spec.pot:.1%}, ts {spec.ts:g} s, "
                               f"b = {spec.b_multiplier:g} zd wd, {spec.loop_hz:g} Hz")
        designs: dict[NodeId, PidDesign] = {}
        try:
            for node in self.drives.nodes:
                designs[node] = self._design_joint(node, spec, paper_gains)
        except DesignError as exc:
            self.supervisor.finish(f"design refused: {exc}")
            raise
        misses = [f"joint {n}: {'; '.join(d.verification.failures)}"
                  for n, d in designs.items() if not d.verification.meets_spec]
        if misses:  # only the paper's gains get here: ours are refused when they miss
            self.note("warning", f"{source} gains miss the spec on the identified models "
                                 f"({' | '.join(misses)}); downloaded as asked, for comparison")
        self.drives.bring_to(self.drives.nodes, PowerState.READY)
        profile = self.profile
        for node, design in designs.items():
            model = self.profile.model(node) or {}
            self.drives.write_params(node, drive_parameters(design, model))
            self.verified_gains.add(node)
            record = {**drive_parameters(design, model), "source": source,
                      "spec": vars_of(spec), "verification": verification_record(design),
                      "provenance": {"session": self.log.session_id, "date": _today()}}
            profile = profile.with_gains(node, record)
            self.log.record("/design", DESIGN, self.clock.now(), {"node_id": node, **record})
        profile.save(self.paths.profile)
        self.profile = profile
        self.log.profile(profile.to_json())
        self.supervisor.finish(f"{source} gains verified and downloaded (read back)")
        return designs

    def _design_joint(self, node: NodeId, spec: DesignSpec, paper_gains: bool) -> PidDesign:
        model = self.profile.model(node)
        if model is None:
            raise DesignError(f"joint {node}: no model")
        spec = replace(spec, v_limit=min(spec.v_limit, self._limits[node].v_max))
        quantum = self._limits[node].quantum_deg
        try:
            if not paper_gains:
                return design_pid(model["K"], model["a"], spec, quantum)
            gains = replace(PAPER_EQ9_GAINS[node], loop_hz=spec.loop_hz, v_limit=spec.v_limit)
            return PidDesign(**vars(gains),
                             verification=verify_pid(model["K"], model["a"], gains, spec,
                                                     quantum))
        except DesignError as exc:
            raise DesignError(f"joint {node}: {exc}") from None

    def step_test(self, node: NodeId, amplitude_deg: float,
                  duration_s: float = 1.0) -> StepCheck:
        """Step one joint under its downloaded gains and measure the response on the arm.

        The joint steps from where it is by ``amplitude_deg`` and is brought back afterwards;
        the figures come from its feedback frames (python-control's step_info on the data).
        The other joints with verified gains hold where they are meanwhile: on an arm whose
        joints couple, a compliant neighbour would swing with the step's reaction torque.
        """
        if node not in self.verified_gains:
            raise DriveError(f"drive {node} has no verified gains: run design first")
        self.supervisor.design(f"step test of joint {node}: {amplitude_deg:.3g} deg")
        held = sorted(self.verified_gains)
        self.drives.bring_to(held, PowerState.ENABLED, DriveMode.POSITION)
        hold = {n: SetPoint(self.position(n)) for n in held}
        start = self.position(node)
        samples: list[Feedback] = []

        def record(n: NodeId, feedback: Feedback) -> None:
            if n == node:
                samples.append(feedback)

        self.drives.feedback_hooks.append(record)
        sent = self.clock.now()
        feedback = self.drives.clients[node].feedback
        assert feedback is not None  # position() read it
        t0 = first_tick_after(sent, feedback.sampled, self._limits[node].loop_hz)
        self._pending_setpoints = {**hold, node: SetPoint(start + amplitude_deg)}
        try:
            self.run(lambda now: now - t0 >= duration_s)
            self._pending_setpoints = hold
            self.run(lambda now: now - t0 >= 2 * duration_s)
        finally:
            self.drives.feedback_hooks.remove(record)
            self._pending_setpoints = {}
        self.drives.bring_to(held, PowerState.READY)
        out = [f for f in samples if t0 <= f.sampled <= t0 + duration_s]
        check = StepCheck.measure(node, amplitude_deg, start, t0, out)
        self.log.record("/design/step_test", STEP_TEST, self.clock.now(), vars(check))
        self.supervisor.finish(f"step test of joint {node}: overshoot "
                               f"{check.overshoot_pct:.2f} %, ts {check.settling_time_s:.3f} s")
        return check

    def load_gains(self) -> None:
        """Download the profile's gains to the drives and read them back."""
        missing = [n for n in self.drives.nodes if self.profile.gains(n) is None]
        if missing:
            raise DriveError(f"the profile has no gains for joint(s) {missing}: run design")
        self.drives.bring_to(self.drives.nodes, PowerState.READY)
        for node in self.drives.nodes:
            gains = self.profile.gains(node) or {}
            self.drives.write_params(node, {k: gains[k] for k in GAIN_KEYS})
            self.verified_gains.add(node)
        self.note("info", "gains from the profile downloaded and read back")

    # -- TEACH -------------------------------------------------------------------------------

    def teach(self, name: str, jog: Sequence[JogMove] | None = None,
              max_duration: float = 600.0) -> Route:
        """Record a route by lead-through (``jog`` None) or by jogging, and store it.

        Lead-through puts the drives in FREE and ends when the arm has moved and then been
        still for a second (or after ``max_duration``). Jogging moves each listed joint at the
        teach speed for its time, one after the other, the drives holding between moves.
        """
        check_name(name)
        how = "lead-through" if jog is None else "jogging"
        self.supervisor.teach(f"teach route {name!r} by {how}")
        recorder = RouteRecorder(self.drives.nodes)
        self.drives.feedback_hooks.append(recorder.observe)
        try:
            if jog is None:
                self.drives.bring_to(self.drives.nodes, PowerState.ENABLED, DriveMode.FREE)
                self.note("info", "drives compliant: move the arm along the route")
                self.run(lambda now: recorder.travel() > 1.0
                         and recorder.still_since(now, STILL_TIME, STILL_BAND), max_duration)
            else:
                self._jog(jog)
        finally:
            self.drives.feedback_hooks.remove(recorder.observe)
            self._pending_setpoints = {}
        self._hold()
        period = self.drives.read_param(self.drives.nodes[0], "feedback_period")
        route = recorder.route(name, period, {
            "taught_by": how, "session": self.log.session_id, "date": _today(),
            "bus": self.connection.description})
        self.routes.save(route)
        self.route = route
        self.log.record("/teach/route", ROUTE, self.clock.now(),
                        {"name": name, **route.info, "t": route.t.tolist(),
                         "q": route.q.tolist()})
        self.supervisor.finish(f"route {name!r} taught: {len(route.t)} samples, "
                               f"{route.duration:.2f} s, stored")
        return route

    def _jog(self, moves: Sequence[JogMove]) -> None:
        self.drives.bring_to(self.drives.nodes, PowerState.ENABLED, DriveMode.POSITION)
        start = {n: self.position(n) for n in self.drives.nodes}
        limits = {n: (self._limits[n].min_deg, self._limits[n].max_deg)
                  for n in self.drives.nodes}
        jogger = Jogger(start, limits)
        for move in moves:
            begin = self.clock.now()
            jogger.press(move.node_id, move.direction)

            def jog_step(now: float, begin: float = begin, move: JogMove = move) -> bool:
                if now - begin >= move.seconds:
                    jogger.release(move.node_id)
                self._pending_setpoints = jogger.step(now)
                return now - begin >= move.seconds and not jogger.moving

            self.run(jog_step)
        end = self.clock.now()
        self.run(lambda now: now - end >= STILL_TIME)  # hold still: the route ends at rest

    def _hold(self) -> None:
        """Hold the joints where they are: in POSITION with verified gains, else READY."""
        if self.gains_not_verified() is None:
            self.drives.bring_to(self.drives.nodes, PowerState.ENABLED, DriveMode.POSITION)
        else:
            self.drives.bring_to(self.drives.nodes, PowerState.READY)

    # -- PLAYBACK ----------------------------------------------------------------------------

    def select_route(self, name: str) -> Route:
        """Take a stored route as the one to play back."""
        self.route = self.routes.load(name)
        return self.route

    def playback(self, override: float = 1.0, feedforward: bool = True,
                 tolerance: float = PATH_TOLERANCE,
                 operator: Callable[[float, Playback], None] | None = None) -> PlaybackResult:
        """Play the selected route back on the drives and report the tracking errors.

        Raises
        ------
        PlaybackError
            If the route leaves the joint limits (refused before anything moves) or a joint
            leaves its path tolerance (every joint stopped under control, supervisor FAULT).
        """
        route = self.route
        name = route.name if route is not None else "?"
        self.supervisor.playback(f"play back {name!r} at {override:.0%}"
                                 f"{'' if feedforward else ', no feed-forward'}")
        assert route is not None  # the supervisor's guard
        nodes = self.drives.nodes
        limits = [self._playback_limits(n) for n in nodes]
        period = self.drives.cycle_period
        try:
            trajectory = prepare(route, limits, period, override)
        except PlaybackError as exc:
            self.supervisor.finish(f"playback refused: {exc}")
            raise
        if trajectory.scale > 1.0 / override + 1e-9:
            self.note("warning", f"route {name!r} is faster than the joints allow: played "
                                 f"{trajectory.scale * override:.2f} times slower")
        # Smooth references want the loop on the error: the weights are for steps (see
        # docs/method.md); they are restored afterwards.
        for node in nodes:
            self.drives.write_params(node, TRACKING_WEIGHTS)
        self.drives.bring_to(nodes, PowerState.ENABLED, DriveMode.POSITION)
        here = [self.position(n) for n in nodes]
        move = approach(here, route.q[0], limits, period)
        models = {n: self._feedforward_model(n) for n in nodes} if feedforward else None
        lead = 0.5 * period + 0.5 / self._limits[nodes[0]].loop_hz
        run = Playback(route, trajectory, move, nodes, models, tolerance, lead)
        self.drives.feedback_hooks.append(self._tracked(run))
        self.drives.streaming = True
        try:
            self.run(lambda now: self._playback_step(run, now, operator))
        except PlaybackError as exc:
            self._detach(run)  # the stop must not be judged against the path
            self._controlled_stop()
            self.supervisor.fault(str(exc))
            self.note("error", f"{exc}: every joint stopped")
            raise
        finally:
            self._detach(run)
        self._restore_weights()
        result = PlaybackResult(route.name, override, feedforward, trajectory.scale,
                                run.report(), run)
        self.log.record("/playback/report", PLAYBACK_REPORT, self.clock.now(),
                        result.record())
        self.supervisor.finish(f"playback of {name!r} done")
        return result

    def _tracked(self, run: Playback) -> Callable[[NodeId, Feedback], None]:
        """Return the feedback hook that checks the path and logs every tracked sample."""
        def track(node: NodeId, feedback: Feedback) -> None:
            sample = run.observe(node, feedback)
            if sample is not None:
                self.log.record("/playback/tracking", TRACKING_SAMPLE, feedback.sampled,
                                {"node_id": node, **vars(sample)})

        self._tracking_hook = track
        return track

    def _detach(self, run: Playback) -> None:
        self.drives.streaming = False
        if self._tracking_hook in self.drives.feedback_hooks:
            self.drives.feedback_hooks.remove(self._tracking_hook)

    def _playback_step(self, run: Playback, now: float,
                       operator: Callable[[float, Playback], None] | None) -> bool:
        if operator is not None:
            operator(now, run)
        for node, setpoint in run.step(now).items():
            self.drives.clients[node].setpoint = setpoint
        return run.done

    def _playback_limits(self, node: NodeId) -> PlaybackLimits:
        """Speed and acceleration a joint can follow with voltage to spare for control."""
        model = self.profile.model(node) or {}
        lim = self._limits[node]
        headroom = PLAYBACK_VOLTAGE_SHARE * lim.v_max
        speed = min(self.drives.read_param(node, "velocity_limit"),
                    model["K"] * headroom / max(model["a"], 1e-9))
        return PlaybackLimits(lim.min_deg, lim.max_deg, speed, model["K"] * headroom)

    def _feedforward_model(self, node: NodeId) -> FeedforwardModel:
        model = self.profile.model(node) or {}
        return FeedforwardModel(model["K"], model["a"], model["coulomb"])

    def _controlled_stop(self) -> None:
        """Quick-stop every drive (each brakes, then holds) and wait until they have."""
        for node in self.drives.nodes:
            self.drives.command(node, DriveCommand.QUICK_STOP)
        self.drives.run_for(0.3)

    def _restore_weights(self) -> None:
        for node in self.drives.nodes:
            gains = self.profile.gains(node)
            if gains is not None:
                self.drives.write_params(node, {k: gains[k] for k in TRACKING_WEIGHTS})

    # -- logging hooks -----------------------------------------------------------------------

    def _on_change(self, change: StateChange) -> None:
        self.log.state_change(change.time, change.source.name, change.dest.name,
                              change.trigger, change.reason)
        self.say(f"{change.source.name} -> {change.dest.name}: {change.reason}")

    def _log_frame(self, msg: can.Message, tx: bool) -> None:
        self.log.frame(msg, tx, self.clock.now())

    def _log_joint(self, node: NodeId, feedback: Feedback) -> None:
        client = self.drives.clients[node]
        setpoint = client.setpoint.position if client.setpoint is not None else None
        self.log.joint_state(feedback.t, {
            "node_id": node, "position_deg": feedback.position, "setpoint_deg": setpoint,
            "error_deg": None if setpoint is None else setpoint - feedback.position,
            "velocity_dps": feedback.velocity, "voltage": feedback.voltage,
            "saturated": feedback.saturated,
            "power_state": client.state.name if client.state is not None else None,
            "mode": client.mode.name if client.mode is not None else None})

    @property
    def state(self) -> SupervisorState:
        """The supervisor's state."""
        return self.supervisor.state


#: The controlled stop brakes with u = -g v: g puts the braking pole at this multiple of the
#: joint's own pole a, fast but well inside the drive's velocity-estimate bandwidth.
BRAKING_POLE_RATIO = 3.0


def drive_parameters(design: PidGains, model: dict[str, Any]) -> dict[str, float]:
    """Return the drive parameters of a design (and the braking gain from the model)."""
    stop_gain = min(max(BRAKING_POLE_RATIO * model.get("a", 0.0) / model.get("K", 1.0), 0.01),
                    10.0)
    values = {**design.parameters(), "stop_gain": stop_gain}
    return {k: values[k] for k in GAIN_KEYS}


def verification_record(design: PidDesign) -> dict[str, Any]:
    """Return a design's verification as a JSON-ready record (complex poles as pairs)."""
    record = vars_of(design.verification)
    for key in ("poles_z", "poles_s"):
        record[key] = [[p.real, p.imag] for p in getattr(design.verification, key)]
    return record


def model_values(result: FitResult) -> dict[str, float]:
    """Return the model of a fit as profile values."""
    model = result.require()
    return {"K": model.K, "a": model.a, "coulomb": model.coulomb, "K_std": model.K_std,
            "a_std": model.a_std, "coulomb_std": model.coulomb_std}


def fit_record(result: FitResult) -> dict[str, Any]:
    """Return a fit as a JSON-ready record (model, per-step estimates, formula estimate)."""
    formula = result.formula
    return {
        "model": model_values(result) if result.ok else None,
        "refusal": result.refusal,
        "worst_nrmse_pct": result.worst_nrmse_pct if result.per_step else None,
        "per_step": [vars_of(s) for s in result.per_step],
        "formula": vars_of(formula) if formula is not None else None,
    }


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


def _today() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
