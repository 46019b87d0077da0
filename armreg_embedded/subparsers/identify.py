"""``armreg identify``: step each joint under P control and store the identified models."""

from __future__ import annotations

import argparse
from dataclasses import replace

from armreg_embedded.identify import JointPlan, paper_plan
from armreg_embedded.phases.identify import IdentifyRunner, fit_record
from armreg_embedded.report import formula_notes, models_table
from armreg_embedded.subparsers.common import add_bus_arguments, open_session


def _node_values(text: str) -> dict[int, float]:
    pairs = (item.split("=") for item in text.split(","))
    try:
        return {int(node): float(value) for node, value in pairs}
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NODE=VALUE[,NODE=VALUE…], got {text!r}")\
            from None


def _steps(text: str) -> tuple[float, ...]:
    try:
        steps = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected step sizes in deg, got {text!r}") from None
    if not steps or min(steps) <= 0:
        raise argparse.ArgumentTypeError("step sizes must be positive")
    return steps


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``identify``."""
    parser = subparsers.add_parser(
        "identify", help="identify every joint's model from P-controlled steps",
        description="IDENTIFY: the paper's plan (P = 0.06, 0.095, 0.165 V/deg; steps 5…50 deg "
                    "by 5, each held until settled, then back), least-squares fit of K, a and "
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
    parser.add_argument("--steps", type=_steps, help="step sizes, deg (default 5,10,…,50)")
    parser.add_argument("--simultaneous", action="store_true",
                        help="all joints step together, each under its own drive's P loop "
                             "(default, as the paper: one joint at a time, the others held)")


def plans_from(args: argparse.Namespace, nodes: tuple[int, ...]) -> tuple[JointPlan, ...]:
    """Return the paper's plan with the command line's changes."""
    plans = []
    for plan in paper_plan(nodes):
        plans.append(replace(plan, p_gain=args.p_gain.get(plan.node_id, plan.p_gain),
                             hold_gain=args.hold_gain.get(plan.node_id),
                             steps_deg=args.steps or plan.steps_deg))
    return tuple(plans)


def _do_identify(args: argparse.Namespace) -> int:
    with open_session(args) as session:
        fits = IdentifyRunner(session).run(plans_from(args, session.drives.nodes),
                                           sequential=not args.simultaneous)
        print(models_table({n: fit_record(f) for n, f in fits.items()}))
        print("paper's formula method on the representative steps:")
        print(formula_notes(fits))
    return 0
