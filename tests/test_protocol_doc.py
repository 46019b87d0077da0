"""docs/protocol.md is generated from the DBC, complete, and its bus-load budget holds."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import cantools
import pytest
from cantools.database.can import Database

from dbc import protocol

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "protocol_doc.py"
DOC = ROOT / "docs" / "protocol.md"
DBC = ROOT / "dbc" / "armreg.dbc"
FIX = "run python tools/protocol_doc.py --write"


@pytest.fixture(scope="module")
def tool() -> ModuleType:
    # tools/ is a folder of scripts, not a package: load the script from its path.
    spec = importlib.util.spec_from_file_location("protocol_doc", TOOL)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def dbc() -> Database:
    # Read the DBC file directly, not through the codec, so the checks below are independent.
    db = cantools.database.load_file(DBC, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


@pytest.fixture(scope="module")
def figures() -> dict[str, Any]:
    result = run_tool("--json")
    assert result.returncode == 0, result.stderr
    loaded: dict[str, Any] = json.loads(result.stdout)
    return loaded


def run_tool(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                          cwd=ROOT, check=False, timeout=120)


def worst_case_bits(dlc: int) -> int:
    # Base frame: 47 + 8n bits SOF..IFS, at most one stuff bit per 4 of the 34 + 8n stuffed.
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def cycle_ms(message: cantools.database.can.Message) -> int:
    attribute = message.dbc.attributes.get("GenMsgCycleTime") if message.dbc else None
    return int(attribute.value) if attribute is not None else 0


def section(doc: str, title: str) -> str:
    match = re.search(rf"^### {re.escape(title)}\n(.*?)(?=^##)", doc, re.M | re.S)
    assert match, f"no section '### {title}' in docs/protocol.md"
    return match[1]


def test_committed_doc_is_the_generated_text(tool: ModuleType) -> None:
    committed = DOC.read_text(encoding="utf-8") if DOC.is_file() else ""
    assert committed == tool.render(), f"docs/protocol.md is stale; {FIX}"


def test_check_accepts_the_committed_doc() -> None:
    result = run_tool("--check")
    assert result.returncode == 0, result.stderr


def test_every_message_and_signal_is_documented(dbc: Database) -> None:
    doc = DOC.read_text(encoding="utf-8")
    for message in dbc.messages:
        text = section(doc, re.sub(r"^DRIVE\d+_", "DRIVEn_", message.name))
        if message.name.startswith("DRIVE"):
            assert f"0x{message.frame_id:03X} ({message.name})" in text
        else:
            assert f"| ID | 0x{message.frame_id:03X} |" in text
        for signal in message.signals:
            row = f"| `{signal.name}` | {signal.start} | {signal.length} |"
            assert row in text, f"{message.name}.{signal.name} missing from docs/protocol.md"


def test_worst_case_eight_byte_frame_is_135_bits() -> None:
    assert worst_case_bits(8) == 135
    assert [protocol.frame_bits(n) for n in range(9)] == [worst_case_bits(n) for n in range(9)]


def test_bus_load_matches_an_independent_recomputation(dbc: Database,
                                                       figures: dict[str, Any]) -> None:
    bitrate = int(dbc.dbc.attributes["Baudrate"].value) if dbc.dbc else 0
    cyclic_bits = sum(1000 / cycle_ms(m) * worst_case_bits(m.length)
                      for m in dbc.messages if cycle_ms(m) > 0)
    expected = 100 * cyclic_bits / bitrate
    event_bits = sum(r["frames_per_s"] * worst_case_bits(r["dlc"])
                     for r in figures["messages"] if r["traffic"] == "event")
    with_events = expected + 100 * event_bits / bitrate

    assert figures["bitrate"] == bitrate == 1_000_000
    assert figures["cyclic_load_pct"] == pytest.approx(expected)
    assert figures["with_events_load_pct"] == pytest.approx(with_events)
    assert expected < with_events <= 50.0
    doc = DOC.read_text(encoding="utf-8")
    assert f"Cyclic traffic: **{expected:.2f} %**" in doc
    assert f"With the event allowance: **{with_events:.2f} %**" in doc


def test_every_event_message_has_an_allowance(dbc: Database,
                                             figures: dict[str, Any]) -> None:
    covered = {i for r in figures["messages"] if r["traffic"] == "event" for i in r["ids"]}
    event_driven = {m.frame_id for m in dbc.messages if m.send_type != "Cyclic"}
    assert event_driven <= covered


def test_load_prints_the_table_and_the_budget() -> None:
    result = run_tool("--load")
    assert result.returncode == 0, result.stderr
    assert "| DRIVE1_SETPOINT | 0x181 | cyclic | 8 | 500 | 135 | 67500 |" in result.stdout
    assert "Budget: ≤ 50 %" in result.stdout


def test_check_fails_on_a_modified_copy(tmp_path: Path) -> None:
    copy = tmp_path / "protocol.md"
    copy.write_text(DOC.read_text(encoding="utf-8").replace("| 2 ms |", "| 3 ms |", 1),
                    encoding="utf-8")
    result = run_tool("--check", "--doc", str(copy))
    assert result.returncode == 1
    assert result.stderr.startswith(f"error: {copy} differs from dbc/armreg.dbc; {FIX}")


def test_write_creates_a_doc_that_passes_check(tmp_path: Path) -> None:
    target = tmp_path / "docs" / "protocol.md"
    assert run_tool("--write", "--doc", str(target)).returncode == 0
    assert target.read_text(encoding="utf-8") == DOC.read_text(encoding="utf-8")
    assert run_tool("--check", "--doc", str(target)).returncode == 0


def test_over_budget_is_an_error(tool: ModuleType, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(tool, "BUDGET_PCT", 10.0)
    assert tool.main(["--load"]) == 1
    assert re.search(r"^error: worst-case bus load [\d.]+ % exceeds 10 %$",
                     capsys.readouterr().err, re.M)


def test_event_message_without_allowance_is_an_error(
        tool: ModuleType, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    allowances = dict(tool.EVENT_ALLOWANCES)
    del allowances["ESTOP"]
    monkeypatch.setattr(tool, "EVENT_ALLOWANCES", allowances)
    assert tool.main(["--json"]) == 1
    assert "error: ESTOP is event-driven but has no allowance" in capsys.readouterr().err
