"""Command-line details that need no arm: the route store commands, pacing, errors."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from armreg_embedded.cli import main
from armreg_embedded.simulator import open_embedded

WELD_SEAM = Path(__file__).parent / "data" / "hand" / "weld_seam.csv"


def test_teach_imports_lists_and_exports_routes(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    data = ["--data", str(tmp_path)]
    assert main(["teach", "--name", "seam", "--import", str(WELD_SEAM), *data]) == 0
    assert main(["teach", "--list", *data]) == 0
    listing = capsys.readouterr().out
    assert "seam: 12.00 s, 1201 samples, import" in listing
    out = tmp_path / "out.csv"
    assert main(["teach", "--name", "seam", "--export", str(out), *data]) == 0
    assert out.read_text().splitlines()[0] == "t,j1,j2,j3"
    assert len(out.read_text().splitlines()) == 1202
    assert main(["teach", "--name", "nothing", "--export", str(out), *data]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: no route 'nothing'") and err.count("\n") == 1


def test_a_bad_route_file_changes_nothing(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("time,a,b,c\n0,0,0,0\n")
    assert main(["teach", "--name", "x", "--import", str(bad), "--data", str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith("error: ")
    assert not (tmp_path / "routes").exists()


def test_paced_simulation_keeps_to_the_wall_clock() -> None:
    with open_embedded(paced=True) as connection:
        start = time.monotonic()
        connection.clock.wait_until(0.3)
        assert time.monotonic() - start >= 0.29
        assert connection.clock.now() == pytest.approx(0.3)
