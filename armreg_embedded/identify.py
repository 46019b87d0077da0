"""IDENTIFY: step each joint under the drive's P controller, record the responses, fit the model.

The plan is the paper's: per joint a P gain (0.06, 0.095, 0.165 V/deg) and set-point steps of
5, 10, …, 50 deg, each held until the joint has settled and then taken back, so every
amplitude gives two responses (out and back). The run is tick-based: :meth:`Identification.step`
is called once per host cycle with the time and never waits.
"""

from __future__ import annotations

import bisect
import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from armreg_embedded.cycle import Feedback, SetPoint, first_tick_after
from armreg_embedded.defaults import PAPER_P_GAINS, PAPER_STEPS_DEG
from armreg_embedded.fit import FitResult, StepResponse, fit_joint
from dbc.errors import ArmregError
from dbc.typechecking import NodeId

#: Paper's representative steps, deg, per joint (its gains and steps: armreg_embedded.defaults).
PAPER_REPRESENTATIVE_DEG: dict[NodeId, float] = {1: 30.0, 2: 25.0, 3: 30.0}


@dataclass(frozen=True)
class JointPlan:
    """How one joint is identified.

    Attributes
    ----------
    node_id : int
        The joint's drive.
    p_gain : float
        Proportional gain during identification, V/deg.
    steps_deg : tuple of float
        Step amplitudes, deg (taken in the direction that stays inside the joint's limits).
    representative_deg : float
        Step the paper's formula estimate reads.
    settle_window : float
        The joint counts as settled when it moved less than ``settle_band_counts`` encoder
        counts over this long, s.
    settle_band_counts : float
        See ``settle_window``.
    min_hold : float
        Shortest time a step is held, s.
    max_hold : float
        Longest time a step may take to settle before identification is refused, s.
    hold_gain : float or None
        Proportional gain the drive holds this joint with while another joint steps
        (sequential identification), V/deg; None holds it with ``p_gain``, as the paper.
    """

    node_id: NodeId
    p_gain: float
    steps_deg: tuple[float, ...] = PAPER_STEPS_DEG
    representative_deg: float = 30.0
    settle_window: float = 0.3
    settle_band_counts: float = 2.0
    min_hold: float = 0.5
    max_hold: float = 30.0
    hold_gain: float | None = None

    @property
    def holding_gain(self) -> float:
        """Return the P gain this joint is held with while another one steps, V/deg."""
        return self.p_gain if self.hold_gain is None else self.hold_gain


def paper_plan(nodes: Sequence[NodeId]) -> tuple[JointPlan, ...]:
    """Return the paper's plan for the given joints (node ids 1–3 have the paper's gains)."""
    return tuple(JointPlan(n, PAPER_P_GAINS.get(n, 0.1),
                           representative_deg=PAPER_REPRESENTATIVE_DEG.get(n, 30.0))
                 for n in nodes)


class IdentificationError(ArmregError, RuntimeError):
    """Identification could not be completed or its result must not be used."""


@dataclass(frozen=True)
class JointLimits:
    """What the drive reported of a joint before identification."""

    quantum_deg: float
    v_max: float
    loop_hz: float
    min_deg: float
    max_deg: float


@dataclass(frozen=True)
class RecordedStep:
    """A recorded step with the absolute set-points around it (for the session log)."""

    node_id: NodeId
    index: int
    start_setpoint: float
    setpoint: float
    start_angle: float
    response: StepResponse


class _Phase(enum.Enum):
    SETTLE_START = enum.auto()
    STEP = enum.auto()
    DONE = enum.auto()


@dataclass
class _JointRun:
    plan: JointPlan
    limits: JointLimits
    base: float
    direction: float
    targets: list[float]
    phase: _Phase = _Phase.SETTLE_START
    index: int = -1
    setpoint: float = 0.0
    #: The step's instant: the drive's first tick with the new set-point, s; None until the
    #: set-point's frame has gone out (it is dated from the frame, not from the decision).
    step_start: float | None = 0.0
    stepped_at: float = 0.0  # when the step was decided, s
    tick_seen: float = 0.0  # a sample time of the drive's ticks, s
    start_angle: float = 0.0
    start_setpoint: float = 0.0
    samples_t: list[float] = field(default_factory=list)
    samples_y: list[float] = field(default_factory=list)
    recorded: list[RecordedStep] = field(default_factory=list)


def _targets(plan: JointPlan, base: float, limits: JointLimits) -> tuple[float, list[float]]:
    """Choose the step direction that keeps the largest step inside the limits."""
    reach = max(plan.steps_deg)
    margin = 2.0
    for direction in (1.0, -1.0):
        if limits.min_deg + margin <= base + direction * reach <= limits.max_deg - margin:
            targets: list[float] = []
            for amplitude in plan.steps_deg:
                targets += [base + direction * amplitude, base]
            return direction, targets
    raise IdentificationError(
        f"joint {plan.node_id}: a {reach:g} deg step from {base:.1f} deg leaves its limits "
        f"[{limits.min_deg:g}, {limits.max_deg:g}]")


class Identification:
    """The identification of several joints at once, each with its own plan.

    Parameters
    ----------
    plans : sequence of JointPlan
        One plan per joint.
    limits : dict
        Per node, the drive's encoder quantum, supply, loop rate and position limits.
    start : dict
        Per node, the joint angle where identification starts, deg.
    now : float
        Start time, s.
    """

    def __init__(self, plans: Sequence[JointPlan], limits: dict[NodeId, JointLimits],
                 start: dict[NodeId, float], now: float) -> None:
        self._runs: dict[NodeId, _JointRun] = {}
        for plan in plans:
            direction, targets = _targets(plan, start[plan.node_id], limits[plan.node_id])
            run = _JointRun(plan, limits[plan.node_id], start[plan.node_id], direction,
                            targets, setpoint=start[plan.node_id], step_start=now)
            self._runs[plan.node_id] = run

    @property
    def done(self) -> bool:
        """True once every joint has run all its steps."""
        return all(r.phase is _Phase.DONE for r in self._runs.values())

    def setpoints(self) -> dict[NodeId, SetPoint]:
        """Return the set-point each joint should have now."""
        return {n: SetPoint(r.setpoint) for n, r in self._runs.items()}

    def observe(self, node: NodeId, feedback: Feedback) -> None:
        """Record one feedback sample of a joint (called for every feedback frame)."""
        run = self._runs.get(node)
        if run is None or run.phase is _Phase.DONE:
            return
        run.samples_t.append(feedback.sampled)
        run.samples_y.append(feedback.position)

    def step(self, now: float, arrivals: Mapping[NodeId, float | None]) -> list[RecordedStep]:
        """Advance every joint's plan; return the steps completed in this cycle.

        Parameters
        ----------
        now : float
            The cycle's time, s.
        arrivals : mapping
            Per joint, when the frame of its current set-point reached its drive, s
            (:attr:`~armreg_embedded.cycle.DriveClient.setpoint_arrival`): a step begins at
            the drive's first tick after its frame arrived.

        Raises
        ------
        IdentificationError
            If a joint does not settle within its plan's ``max_hold``.
        """
        completed: list[RecordedStep] = []
        for node, run in self._runs.items():
            arrival = arrivals.get(node)
            if run.step_start is None and arrival is not None and arrival >= run.stepped_at:
                run.step_start = first_tick_after(arrival, run.tick_seen, run.limits.loop_hz)
            if run.phase is _Phase.DONE or not self._settled(run, now):
                continue
            if run.phase is _Phase.STEP:
                completed.append(self._record(run))
            self._next_step(run, now)
        return completed

    def _settled(self, run: _JointRun, now: float) -> bool:
        held = now - (run.stepped_at if run.step_start is None else run.step_start)
        if held > run.plan.max_hold:
            raise IdentificationError(
                f"joint {run.plan.node_id}: step to {run.setpoint:.2f} deg did not settle "
                f"within {run.plan.max_hold:g} s")
        if run.step_start is None or held < run.plan.min_hold or not run.samples_t:
            return False  # not yet dated (its frame is not out), or not held long enough
        window_start = run.samples_t[-1] - run.plan.settle_window
        if run.samples_t[0] > window_start:
            return False
        recent = run.samples_y[bisect.bisect_left(run.samples_t, window_start):]
        band = run.plan.settle_band_counts * run.limits.quantum_deg
        return max(recent) - min(recent) <= band

    def _record(self, run: _JointRun) -> RecordedStep:
        assert run.step_start is not None  # a step is settled only once dated
        t = np.array(run.samples_t) - run.step_start
        y = np.array(run.samples_y) - run.start_angle
        keep = t >= 0.0
        response = StepResponse(
            t=t[keep], y=y[keep], step_deg=run.setpoint - run.start_setpoint,
            p_gain=run.plan.p_gain, v_max=run.limits.v_max,
            quantum_deg=run.limits.quantum_deg, loop_hz=run.limits.loop_hz,
            start_error_deg=run.start_setpoint - run.start_angle)
        step = RecordedStep(run.plan.node_id, run.index, run.start_setpoint, run.setpoint,
                            run.start_angle, response)
        run.recorded.append(step)
        return step

    def _next_step(self, run: _JointRun, now: float) -> None:
        run.index += 1
        if run.index >= len(run.targets):
            run.phase = _Phase.DONE
            return
        run.phase = _Phase.STEP
        run.start_angle = run.samples_y[-1]
        run.start_setpoint = run.setpoint
        run.setpoint = run.targets[run.index]
        run.step_start, run.stepped_at, run.tick_seen = None, now, run.samples_t[-1]
        run.samples_t.clear()
        run.samples_y.clear()

    def fit(self) -> dict[NodeId, FitResult]:
        """Fit every joint over all its recorded steps."""
        return {n: fit_joint([s.response for s in r.recorded], r.plan.representative_deg)
                for n, r in self._runs.items()}

    def recorded(self, node: NodeId) -> list[RecordedStep]:
        """Return a joint's recorded steps."""
        return list(self._runs[node].recorded)
