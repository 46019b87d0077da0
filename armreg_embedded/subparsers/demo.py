"""``armreg demo``: the whole pipeline on the embedded simulated arm, with the paper beside it."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from armreg_embedded.design import DesignSpec
from armreg_embedded.identify import paper_plan
from armreg_embedded.report import formula_notes, models_table, tracking_table
from armreg_embedded.session import DataPaths, Session, fit_record
from armreg_embedded.simulator import open_embedded
from armreg_embedded.subparsers.design import design_and_report

DEFAULT_DIR = Path("armreg-demo")
DEMO_ROUTE = "painting-pass"


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``demo``."""
    parser = subparsers.add_parser(
        "demo", help="identify, design, teach and play back on the simulated arm",
        description="Run IDLE→IDENTIFY→DESIGN→TEACH→PLAYBACK on the embedded simulated arm "
                    "(virtual time) and print the models, the gains and the tracking errors "
                    "beside the paper's.")
    parser.add_argument("--plant", type=Path, help="plant file (TOML); the paper's arm if omitted")
    parser.add_argument("--hand", type=Path, help="hand route (CSV t,j1,j2,j3) to teach")
    parser.add_argument("--log-dir", type=Path, default=DEFAULT_DIR,
                        help=f"folder of the session log, profile and routes (default "
                             f"{DEFAULT_DIR})")
    parser.add_argument("--json", type=Path, help="write the results as JSON to this file")
    parser.add_argument("--realtime", action="store_true", help="run no faster than real time")
    parser.set_defaults(func=_do_demo)


def _do_demo(args: argparse.Namespace) -> int:
    wall_start = time.perf_counter()
    paths = DataPaths(args.log_dir / "profile.json", args.log_dir / "routes", args.log_dir)
    with open_embedded(args.plant, args.hand, paced=args.realtime) as connection:
        session = Session(connection, paths, print)
        try:
            session.start()
            fits = session.identify(paper_plan(session.drives.nodes))
            print(models_table({n: fit_record(f) for n, f in fits.items()}))
            print("paper's formula method on the representative steps:")
            print(formula_notes(fits))
            spec = DesignSpec()
            design_and_report(session, spec, paper_gains=False, step_test=True)
            session.teach(DEMO_ROUTE)
            results = [session.playback(feedforward=ff) for ff in (True, False)]
            print(tracking_table([r.record() for r in results]))
        finally:
            log = session.close()
        sim_seconds = connection.clock.now()
    result: dict[str, Any] = {
        "joints": [
            {"node_id": node,
             "model": {k: (session.profile.model(node) or {})[k] for k in ("K", "a", "coulomb")},
             "gains": {k: (session.profile.gains(node) or {})[k] for k in ("kp", "ki", "kd")},
             "rms_deg": ours.rms_taught_deg, "max_err_deg": ours.max_taught_deg,
             "rms_vs_commanded_deg": ours.rms_deg, "max_vs_commanded_deg": ours.max_err_deg,
             "without_feedforward": {"rms_deg": bare.rms_taught_deg,
                                     "max_err_deg": bare.max_taught_deg}}
            for node, ours, bare in zip(session.drives.nodes, results[0].joints,
                                        results[1].joints, strict=True)],
        "route": DEMO_ROUTE,
        "sim_seconds": sim_seconds,
        "wall_seconds": time.perf_counter() - wall_start,
        "log": str(log),
    }
    print(f"session log: {log}")
    print(f"{sim_seconds:.1f} s simulated in {result['wall_seconds']:.1f} s")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2), encoding="utf-8")
    return 0
