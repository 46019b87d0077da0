"""IDENTIFY as a session phase: step the joints under P control, fit, store the models."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from armreg_embedded.cycle import SetPoint
from armreg_embedded.fit import FitResult
from armreg_embedded.identify import (
    Identification,
    IdentificationError,
    JointPlan,
    RecordedStep,
    paper_plan,
)
from armreg_embedded.phases import PhaseRunner, vars_of
from armreg_embedded.profile import IdentifiedModel
from armreg_embedded.session_log import IDENTIFICATION_FIT, IDENTIFICATION_STEP
from dbc.protocol import DriveMode, PowerState
from dbc.typechecking import NodeId, Seconds


class IdentifyRunner(PhaseRunner):
    """Runs the identification on a session."""

    def run(self, plans: Iterable[JointPlan] | None = None, sequential: bool = True,
            on_step: Callable[[RecordedStep], None] | None = None) -> dict[NodeId, FitResult]:
        """Run the identification and store the models in the profile.

        Sequential (the paper's way) steps one joint at a time while the drives of the other
        planned joints hold theirs where they were, under their P loops; otherwise every
        joint steps at once, each under its own drive's loop (faster, but on an arm whose
        joints couple each response then carries the others' reaction torques).
        ``on_step`` is told of every step as it is recorded (a pendant's progress).

        Raises
        ------
        IdentificationError
            If a fit is refused; the profile is left as it was.
        PhaseError
            If a drive fails during the run; the profile is left as it was.
        """
        s = self.session
        drives = s.drives
        plans = tuple(plans) if plans is not None else paper_plan(drives.nodes)
        s.supervisor.identify(f"identify joints {[p.node_id for p in plans]}")
        for plan in plans:
            drives.write_params(plan.node_id, {
                "kp": plan.p_gain, "ki": 0.0, "kd": 0.0, "setpoint_weight_p": 1.0,
                "setpoint_weight_d": 0.0, "derivative_filter": 0.0})
        nodes = [p.node_id for p in plans]
        drives.bring_to(nodes, PowerState.ENABLED, DriveMode.POSITION)
        s.verified_gains.difference_update(nodes)
        start = {n: s.position(n) for n in nodes}
        hold = {n: SetPoint(angle) for n, angle in start.items()}
        groups = [(p,) for p in plans] if sequential else [plans]
        results: dict[NodeId, FitResult] = {}
        for group in groups:
            if sequential and any(p.hold_gain is not None for p in plans):
                for plan in plans:  # the stepping joint on its P gain, the others held
                    drives.write_params(plan.node_id, {
                        "kp": plan.p_gain if plan is group[0] else plan.holding_gain})
            run = Identification(group, {n: s.limits[n] for n in nodes}, start,
                                 s.clock.now())

            def step(now: Seconds, run: Identification = run) -> bool:
                arrivals = {n: drives.clients[n].setpoint_arrival for n in nodes}
                for recorded in run.step(now, arrivals):
                    self._log_step(recorded, now)
                    if on_step is not None:
                        on_step(recorded)
                drives.cycle.command({**hold, **run.setpoints()})
                return run.done

            try:
                with drives.cycle.subscribe_feedback(run.observe):
                    s.run(step)
            except IdentificationError as exc:
                s.supervisor.finish(f"identification failed: {exc}")
                raise
            results.update(s.compute(run.fit))
        drives.bring_to(nodes, PowerState.READY)
        for node, result in results.items():
            s.log.record("/identify/fit", IDENTIFICATION_FIT, s.clock.now(),
                         {"node_id": node, **fit_record(result)})
        refused = {n: r.refusal for n, r in results.items() if r.refusal is not None}
        if refused:
            reason = "; ".join(f"joint {n}: {why}" for n, why in refused.items())
            s.supervisor.finish(f"identification refused: {reason}")
            raise IdentificationError(f"identification refused: {reason}")
        profile = s.profile
        for node, result in results.items():
            profile = profile.with_model(node, identified_model(result, {
                **s.provenance(), "worst_nrmse_pct": result.worst_nrmse_pct,
                "steps": len(result.per_step),
                "stepping": "sequential" if sequential else "simultaneous",
                "plan": next(vars_of(p) for p in plans if p.node_id == node)}))
        s.store_profile(profile)
        s.supervisor.finish("identification done, models stored")
        return results

    def _log_step(self, step: RecordedStep, now: Seconds) -> None:
        r = step.response
        self.session.log.record("/identify/step", IDENTIFICATION_STEP, now, {
            "node_id": step.node_id, "index": step.index,
            "start_setpoint_deg": step.start_setpoint,
            "setpoint_deg": step.setpoint, "start_angle_deg": step.start_angle,
            "step_deg": r.step_deg, "p_gain": r.p_gain,
            "t": r.t.tolist(), "y": r.y.tolist()})


def identified_model(result: FitResult,
                     provenance: dict[str, Any] | None = None) -> IdentifiedModel:
    """Return the model of a fit as the profile keeps it.

    Raises
    ------
    FitError
        If the fit was refused.
    """
    model = result.require()
    return IdentifiedModel(model.K, model.a, model.coulomb, model.K_std, model.a_std,
                           model.coulomb_std, provenance)


def fit_record(result: FitResult) -> dict[str, Any]:
    """Return a fit as a JSON-ready record (model, per-step estimates, formula estimate)."""
    formula = result.formula
    return {
        "model": identified_model(result).to_json() if result.ok else None,
        "refusal": result.refusal,
        "worst_nrmse_pct": result.worst_nrmse_pct if result.per_step else None,
        "per_step": [vars_of(s) for s in result.per_step],
        "formula": vars_of(formula) if formula is not None else None,
    }
