"""Benchmark: the test suite's wall time, its CPU time, and where the CPU goes, by module.

Runs ``python -m pytest`` as the README does (the workers and the order of pyproject.toml's
``addopts``) with this file loaded as a pytest plugin by each process: it keeps the CPU time
each process spent until its tests were collected, and each test's CPU time (its process's
and its children's, ``resource.getrusage``) and wall time. The suite is CPU-bound on this
machine, so its wall time follows the machine's speed: the figure of ``bench_sim.py`` over
5 simulated seconds is taken before and after, to judge a run by.

Usage: ``python tools/bench_suite.py [--top N] [--json FILE] [-- PYTEST_ARGS...]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Generator
from pathlib import Path
from typing import Any

import bench_sim
import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Where each process of the suite writes its figures (set by this tool for the child).
RESULTS_ENV = "ARMREG_BENCH_SUITE_DIR"

_tests: list[tuple[str, float, float]] = []  # node id, CPU s, wall s
_startup_cpu: list[float] = []


def _cpu_seconds() -> float:
    """Return the CPU time of this process and its waited-for children, s."""
    own, children = (resource.getrusage(resource.RUSAGE_SELF),
                     resource.getrusage(resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


# -- the plugin, in each process of the suite ----------------------------------------------------


def pytest_collection_finish(session: pytest.Session) -> None:
    """Keep the CPU time spent until the tests are collected (start-up and collection)."""
    _startup_cpu.append(_cpu_seconds())


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item: pytest.Item,
                            nextitem: pytest.Item | None) -> Generator[None, object, object]:
    """Time one test, its fixtures' set-up and tear-down included."""
    cpu, wall = _cpu_seconds(), time.perf_counter()
    try:
        return (yield)
    finally:
        _tests.append((item.nodeid, _cpu_seconds() - cpu, time.perf_counter() - wall))


def pytest_sessionfinish(session: pytest.Session) -> None:
    """Write this process's figures where the tool asked."""
    folder = os.environ.get(RESULTS_ENV)
    if folder is None:
        return
    process = os.environ.get("PYTEST_XDIST_WORKER", "main")  # no worker: pytest itself
    Path(folder, f"{process}.json").write_text(json.dumps(
        {"startup_cpu_s": _startup_cpu[0] if _startup_cpu else None, "tests": _tests}))


# -- the tool -----------------------------------------------------------------------------------


def machine_speed() -> float:
    """Return ``bench_sim.py``'s simulated seconds per wall second over 5 simulated s."""
    return bench_sim.run(5.0)["sim_seconds_per_wall_second"]


def _totals(tests: list[dict[str, Any]],
            group: Callable[[dict[str, Any]], str]) -> dict[str, dict[str, Any]]:
    """Return the tests' CPU s, wall s and count by group, the most CPU first."""
    totals: dict[str, dict[str, Any]] = {}
    for test in tests:
        total = totals.setdefault(group(test), {"cpu_s": 0.0, "wall_s": 0.0, "tests": 0})
        total["cpu_s"] += test["cpu_s"]
        total["wall_s"] += test["wall_s"]
        total["tests"] += 1
    return dict(sorted(totals.items(), key=lambda item: -item[1]["cpu_s"]))


def run(pytest_args: list[str]) -> dict[str, Any]:
    """Run the suite once with the plugin; return its figures."""
    before = machine_speed()
    with tempfile.TemporaryDirectory() as folder:
        path = os.pathsep.join(p for p in (str(ROOT / "tools"), os.environ.get("PYTHONPATH"))
                               if p)
        output = Path(folder, "pytest.txt")
        with open(output, "w", encoding="utf-8") as stream:
            started = time.perf_counter()
            child = subprocess.Popen(
                [sys.executable, "-m", "pytest", "-q", "-p", "bench_suite", *pytest_args],
                cwd=ROOT, stdout=stream, stderr=subprocess.STDOUT,
                env={**os.environ, RESULTS_ENV: folder, "PYTHONPATH": path})
            _, status, usage = os.wait4(child.pid, 0)
            wall = time.perf_counter() - started
        lines = output.read_text(encoding="utf-8").splitlines()
        processes = {p.stem: json.loads(p.read_text(encoding="utf-8"))
                     for p in Path(folder).glob("*.json")}
    after = machine_speed()
    every_test = [{"test": node, "worker": name, "cpu_s": cpu, "wall_s": test_wall}
                  for name, figures in sorted(processes.items())
                  for node, cpu, test_wall in figures["tests"]]
    workers = dict(sorted(_totals(every_test, lambda test: test["worker"]).items()))
    for name, worker in workers.items():
        worker["startup_cpu_s"] = processes[name]["startup_cpu_s"]
    return {
        "exit_code": os.waitstatus_to_exitcode(status),
        "summary": lines[-1].strip("= ") if lines else "",
        "wall_s": wall,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "cores": os.cpu_count(),
        "machine_speed_before": before,
        "machine_speed_after": after,
        "workers": workers,
        "modules": _totals(every_test, lambda test: test["test"].split("::")[0]),
        "tests": sorted(every_test, key=lambda test: -test["cpu_s"]),
    }


def main() -> None:
    """Print the benchmark's figures (and write them as JSON with ``--json FILE``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=10, help="modules to print (by CPU time)")
    parser.add_argument("--json", type=Path,
                        help="write the figures, every test's too, as JSON to this file")
    parser.add_argument("pytest_args", nargs=argparse.REMAINDER,
                        help="after --: arguments for pytest")
    args = parser.parse_args()
    figures = run([a for a in args.pytest_args if a != "--"])
    print(f"suite: {figures['summary']} (exit {figures['exit_code']})")
    print(f"wall {figures['wall_s']:.1f} s, CPU {figures['cpu_s']:.1f} s (every process), "
          f"{figures['cpu_s'] / figures['wall_s']:.2f} of {figures['cores']} cores busy")
    print(f"machine: bench_sim.py {figures['machine_speed_before']:.2f}× before, "
          f"{figures['machine_speed_after']:.2f}× after")
    for name, worker in figures["workers"].items():
        startup = worker["startup_cpu_s"]
        print(f"  {name}: {worker['tests']} tests, {worker['wall_s']:.1f} s busy, "
              f"{worker['cpu_s']:.1f} s CPU"
              + (f", start-up and collection {startup:.1f} s CPU" if startup else ""))
    print("modules by CPU time (s):")
    for module, spent in list(figures["modules"].items())[:args.top]:
        print(f"  {spent['cpu_s']:6.1f}  {module} ({spent['tests']} tests, "
              f"{spent['wall_s']:.1f} s wall)")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2), encoding="utf-8")
    if figures["exit_code"] != 0:
        raise SystemExit(f"error: the suite failed (exit {figures['exit_code']})")


if __name__ == "__main__":
    main()
