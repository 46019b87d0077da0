"""``armreg identify``: step each joint under P control and store the identified models."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import TYPE_CHECKING

from armreg_embedded.defaults import PAPER_P_GAINS, PAPER_STEPS_DEG
from armreg_embedded.subparsers.common import (
    add_bus_arguments,
    open_session,
    positive_float,
    step_sizes,
    unknown_joints,
)

if TYPE_CHECKING:
    from armreg_embedded.identify import JointPlan
    from armreg_embedded.session import Session


def _node_values(text: str) -> dict[int, float]:
    """Parse ``NODE=VALUE[,NODE=VALUE…]``: a P gain per joint, V/deg, finite and > 0."""
    pairs = (item.split("=") for item in text.split(","))
    try:
        return {int(node): positive_float(value) for node, value in pairs}
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NODE=VALUE[,NODE=VALUE…], got {text!r}")\
            from None


#: The paper's step sizes as the help shows them: 5,10,…,50.
_PAPER_STEPS = f"{PAPER_STEPS_DEG[0]:g},{PAPER_STEPS_DEG[1]:g},…,{PAPER_STEPS_DEG[-1]:g}"


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``identify``."""
    gains = ", ".join(f"{gain:g}" for _, gain in sorted(PAPER_P_GAINS.items()))
    parser = subparsers.add_parser(
        "identify", help="identify every joint's model from P-controlled steps",
        description=f"IDENTIFY: the paper's plan (P = {gains} V/deg; steps {_PAPER_STEPS} deg, "
                    "each held until settled, then back), least-squares fit of K, a and "
                    "Coulomb friction over all steps, models stored in the profile.")
    add_bus_arguments(parser)
    add_plan_arguments(parser)
    parser.set_defaults(func=_do_identify)


def add_plan_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that change the paper's identification plan."""
    parser.add_argument("--p-gain", type=_node_values, default={},
                        help="identification P gain per joint, V/deg, e.g. 1=0.06,3=0.2")
    parser.add_argument("--hold-gain", type=_node_values, default={},
                        help="P gain per joint, V/deg, that holds it while another joint "
                             "steps (default: its P gain, as the paper)")
    parser.add_argument("--steps", type=step_sizes,
                        help=f"step sizes, deg (default {_PAPER_STEPS})")
    parser.add_argument("--simultaneous", action="store_true",
                        help="all joints step together, each under its own drive's P loop "
                             "(default, as the paper: one joint at a time, the others held)")


def plans_from(args: argparse.Namespace, nodes: tuple[int, ...]) -> tuple[JointPlan, ...]:
    """Return the paper's plan with the command line's changes.

    Raises
    ------
    IdentificationError
        If ``--p-gain`` or ``--hold-gain`` names a joint that is not on the bus.
    """
    from armreg_embedded.identify import IdentificationError, paper_plan

    for option, values in (("--p-gain", args.p_gain), ("--hold-gain", args.hold_gain)):
        if (problem := unknown_joints(option, values, nodes)) is not None:
            raise IdentificationError(problem)
    plans = []
    for plan in paper_plan(nodes):
        plans.append(replace(plan, p_gain=args.p_gain.get(plan.node_id, plan.p_gain),
                             hold_gain=args.hold_gain.get(plan.node_id),
                             steps_deg=args.steps or plan.steps_deg))
    return tuple(plans)


def identify_and_report(session: Session, args: argparse.Namespace) -> None:
    """Identify the joints by the command line's plan; print the models and the paper's."""
    from armreg_embedded.phases.identify import IdentifyRunner, fit_record
    from armreg_embedded.report import formula_notes, models_table

    fits = IdentifyRunner(session).run(plans_from(args, session.drives.nodes),
                                       sequential=not args.simultaneous)
    print(models_table({n: fit_record(f) for n, f in fits.items()}))
    print("paper's formula method on the representative steps:")
    print(formula_notes(fits))


def _do_identify(args: argparse.Namespace) -> int:
    with open_session(args, "identify") as session:
        identify_and_report(session, args)
    return 0
