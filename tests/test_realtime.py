"""The simulated drives as their own real-time process, the host in another, over udp_multicast.

Both run inside a network namespace made for the test, so no multicast leaves it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
from mcap.reader import make_reader

from firmware_sim.netns import NamespaceUnavailableError, network_namespace
from firmware_sim.netns import inside as netns_inside
from firmware_sim.plant import IDEAL_PLANT
from tests.test_playback import _true_profile

CHANNEL = "239.74.163.2"


def _unavailable(reason: str) -> None:
    """Skip without a network namespace, but never in CI (DESIGN.md): there it must exist."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI is set: the cross-process test must run)")
    pytest.skip(reason)


@pytest.fixture
def netns() -> Iterator[str]:
    with ExitStack() as stack:
        try:
            name = stack.enter_context(network_namespace(f"armreg-test-{os.getpid()}"))
        except NamespaceUnavailableError as exc:
            _unavailable(str(exc))
        yield name


def test_host_designs_and_steps_the_drives_of_another_process(netns: str, tmp_path: Path) -> None:
    # The ideal joints: what is under test is the design and the steps across processes in
    # real time, against figures the plant's own model predicts exactly.
    _true_profile(tmp_path / "profile.json", IDEAL_PLANT)
    bus = ["--interface", "udp_multicast", "--channel", CHANNEL]
    # Real-time processes on a machine the other tests keep busy: give them the CPU first
    # (real-time round-robin where allowed: under `nice` alone the host was still starved
    # for over the 200 ms watchdog), and the drives time to outlive a host slowed down by
    # the load (the test ends them anyway).
    inside = netns_inside(netns)
    truth = tmp_path / "truth.mcap"
    drives = subprocess.Popen(
        [*inside, sys.executable, "-m", "firmware_sim", *bus, "--duration", "90",
         "--plant", str(IDEAL_PLANT), "--log", str(truth)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        host = subprocess.run(
            [*inside, sys.executable, "-m", "armreg_embedded", "design", *bus,
             "--data", str(tmp_path), "--step-test"],
            capture_output=True, text=True, timeout=120, check=False)
    finally:
        drives.terminate()
        drives.wait(timeout=10)
    report = f"host stdout:\n{host.stdout}\nhost stderr:\n{host.stderr}"
    assert host.returncode == 0, report
    assert "drives [1, 2, 3] found on udp_multicast" in host.stdout
    assert "verified and downloaded (read back)" in host.stdout
    steps = host.stdout.split("steps on the arm:")[1].splitlines()[3:9]
    linear = [line.split() for line in steps if float(line.split()[1]) < 30.0]
    assert len(linear) == 3
    for _, _, overshoot, settling, *_ in linear:
        # Real time on a shared machine: allow a little for set-point timing jitter.
        assert float(overshoot) <= 6.0 and float(settling) <= 0.14, report
    # The simulator's ground truth saw the joints move in those steps.
    with truth.open("rb") as stream:
        reader = make_reader(stream)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        angles = [m.data for _, _, m in reader.iter_messages(topics=["/sim/truth"])]
    assert meta["armreg-sim"]["plant"] == str(IDEAL_PLANT)
    assert json.loads(meta["armreg-sim"]["joints"])[1]["K"] == 569.0
    assert len(angles) > 100
    first, moved = json.loads(angles[0]), [json.loads(a) for a in angles]
    travel = max(abs(m["joints"][0]["angle_deg"] - first["joints"][0]["angle_deg"])
                 for m in moved)
    assert travel > 1.0
