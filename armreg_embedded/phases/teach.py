"""TEACH as a session phase: record a route by lead-through or by jogging, and store it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from armreg_embedded.phases import PhaseRunner
from armreg_embedded.route import Route, check_name
from armreg_embedded.session_log import ROUTE
from armreg_embedded.teach import STILL_BAND, STILL_TIME, Jogger, RouteRecorder
from dbc.protocol import DriveMode, PowerState
from dbc.typechecking import NodeId, Seconds


@dataclass(frozen=True)
class JogMove:
    """One jog of a teach by jogging: a joint, a direction (+1/-1), for how long, s."""

    node_id: NodeId
    direction: int
    seconds: float


class TeachRunner(PhaseRunner):
    """Teaches routes on a session."""

    def run(self, name: str, jog: Sequence[JogMove] | None = None,
            max_duration: float = 600.0) -> Route:
        """Record a route by lead-through (``jog`` None) or by jogging, and store it.

        Lead-through puts the drives in FREE and ends when the arm has moved and then been
        still for a second (or after ``max_duration``, s). Jogging moves each listed joint at
        the teach speed for its time, one after the other, the drives holding between moves.
        """
        s = self.session
        drives = s.drives
        check_name(name)
        how = "lead-through" if jog is None else "jogging"
        s.supervisor.teach(f"teach route {name!r} by {how}")
        recorder = RouteRecorder(drives.nodes)
        with drives.cycle.subscribe_feedback(recorder.observe):
            if jog is None:
                drives.bring_to(drives.nodes, PowerState.ENABLED, DriveMode.FREE)
                s.note("info", "drives compliant: move the arm along the route")
                s.run(lambda now: recorder.travel() > 1.0
                      and recorder.still_since(now, STILL_TIME, STILL_BAND),
                      timeout=max_duration)
            else:
                self._jog(jog)
        self._hold()
        period = drives.read_param(drives.nodes[0], "feedback_period")
        route = recorder.route(name, period, {
            "taught_by": how, **s.provenance(), "bus": s.connection.description})
        s.routes.save(route)
        s.route = route
        s.log.record("/teach/route", ROUTE, s.clock.now(),
                     {"name": name, **route.info, "t": route.t.tolist(),
                      "q": route.q.tolist()})
        s.supervisor.finish(f"route {name!r} taught: {len(route.t)} samples, "
                            f"{route.duration:.2f} s, stored")
        return route

    def _jog(self, moves: Sequence[JogMove]) -> None:
        s = self.session
        nodes = s.drives.nodes
        s.drives.bring_to(nodes, PowerState.ENABLED, DriveMode.POSITION)
        jogger = Jogger({n: s.position(n) for n in nodes},
                        {n: (s.limits[n].min_deg, s.limits[n].max_deg) for n in nodes})
        for move in moves:
            begin = s.clock.now()
            jogger.press(move.node_id, move.direction)

            def jog_step(now: Seconds, begin: float = begin, move: JogMove = move) -> bool:
                if now - begin >= move.seconds:
                    jogger.release(move.node_id)
                s.drives.cycle.command(jogger.step(now))
                return now - begin >= move.seconds and not jogger.moving

            s.run(jog_step)
        end = s.clock.now()
        s.run(lambda now: now - end >= STILL_TIME)  # hold still: the route ends at rest

    def _hold(self) -> None:
        """Hold the joints where they are: in POSITION with verified gains, else READY."""
        s = self.session
        if s.facts.gains_not_verified() is None:
            s.drives.bring_to(s.drives.nodes, PowerState.ENABLED, DriveMode.POSITION)
        else:
            s.drives.bring_to(s.drives.nodes, PowerState.READY)
