"""Export a log: one CSV per topic (series apart), the raw frames as a candump log."""

from __future__ import annotations

import csv
import itertools
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from armreg_embedded.logs.read import SessionLogFile

#: Payloads and other short lists up to this many items become one CSV column per item.
SHORT_LIST = 8


def _flatten(record: dict[str, Any], cells: dict[str, Any], series: dict[str, list[Any]],
             prefix: str = "") -> None:
    """Split a message into flat cells and its long lists (series), added to the two given.

    Nested objects become dotted columns, short lists (up to SHORT_LIST items, like a CAN
    payload) one column per item ``name[i]``; longer lists go apart as series. Booleans
    become 0 and 1, which plotting tools read as numbers.
    """
    # The values are JSON's own types, so type() tells them apart exactly, at half the
    # cost of isinstance: a long session's export flattens millions of messages.
    for key, value in record.items():
        kind = type(value)
        if kind is dict:
            _flatten(value, cells, series, f"{prefix}{key}.")
        elif kind is list:
            name = prefix + key
            if len(value) > SHORT_LIST:
                series[name] = value
                continue
            for i, item in enumerate(value):
                if type(item) is not dict and type(item) is not list:
                    cells[f"{name}[{i}]"] = int(item) if type(item) is bool else item
        else:
            cells[prefix + key] = int(value) if kind is bool else value  # plottable


def _series_rows(series: dict[str, list[Any]]) -> tuple[list[str], list[list[Any]]] | None:
    """Return the columns and rows of a message's equal-length numeric series, or None.

    A series of numbers is one column; a series of short number lists (a route's q) one
    column per item. Lists of objects (per-step estimates) are no series.
    """
    lengths = {len(v) for v in series.values()}
    if len(lengths) != 1:
        return None
    columns: list[str] = []
    parts: list[list[list[Any]]] = []
    for name, values in series.items():
        if all(isinstance(v, int | float) for v in values):
            columns.append(name)
            parts.append([[v] for v in values])
        elif all(isinstance(v, list) and all(isinstance(x, int | float) for x in v)
                 for v in values):
            columns += [f"{name}[{i}]" for i in range(len(values[0]))]
            parts.append(values)
    if not columns:
        return None
    return columns, [list(itertools.chain.from_iterable(p[i] for p in parts))
                     for i in range(lengths.pop())]


def _topic_file(topic: str) -> str:
    return topic.strip("/").replace("/", "_") or "root"


def _write_csv(path: Path, header: list[str], rows: Iterable[list[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(header)
        writer.writerows(rows)


class _TopicCsv:
    """One topic's CSV, written as its messages come, though later ones may bring new fields.

    Rows go to a body file with the columns known so far (new columns at the end); the
    header, known only at the end, is written before the body, each row padded to it (the
    body copied as it is where every row already has every column).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.columns: dict[str, int] = {}
        self.rows = 0
        # Messages of a topic mostly share their fields: their cell positions are kept,
        # None where the fields are the first columns in order.
        self._layouts: dict[tuple[str, ...], tuple[list[int] | None, int]] = {}
        self._narrowest = 0  # cells in the shortest row written (0: none yet)
        self._body_path = path.with_name(path.name + ".part")
        self._body = open(self._body_path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._writer = csv.writer(self._body)

    def add(self, row: dict[str, Any]) -> None:
        """Append one message's row (column name to value)."""
        fields = tuple(row)
        if fields in self._layouts:
            layout, width = self._layouts[fields]
        else:
            positions = [self.columns.setdefault(key, len(self.columns)) for key in fields]
            layout = None if positions == list(range(len(positions))) else positions
            width = max(positions, default=-1) + 1
            self._layouts[fields] = layout, width
        if layout is None:
            self._writer.writerow(row.values())
        else:
            cells: list[Any] = [""] * width
            for position, value in zip(layout, row.values(), strict=True):
                cells[position] = value
            self._writer.writerow(cells)
        self._narrowest = width if not self.rows else min(self._narrowest, width)
        self.rows += 1

    def finish(self) -> Path:
        """Write the CSV with its header and remove the body file; return its path."""
        self._body.close()
        width = len(self.columns)
        with open(self._body_path, newline="", encoding="utf-8") as body, \
                open(self.path, "w", newline="", encoding="utf-8") as stream:
            writer = csv.writer(stream)
            writer.writerow(self.columns)
            if self._narrowest == width:  # every row has every column: the body as it is
                shutil.copyfileobj(body, stream)
            else:
                writer.writerows(cells + [""] * (width - len(cells)) for cells in csv.reader(body))
        self._body_path.unlink()
        return self.path


def export_csv(log: SessionLogFile, folder: Path) -> list[Path]:
    """Write one CSV per topic, and one per message for messages that carry series.

    Each topic's CSV has a row per message, in the order they were logged:
    ``log_time_ns``, ``publish_time_ns``, ``t_s`` (log time, s from the first message) and
    the message's flat fields (see :func:`_flatten`). Messages whose long lists are series
    of equal length (an identification step's t and y, a route's t and q) also get
    ``<topic>/<k>.csv``, k the message's index in its topic, named in the topic CSV's
    ``series`` column. Lists of objects (a fit's per-step estimates, a design's poles) are
    left to the JSON. The log is read once.

    Returns
    -------
    list of Path
        The files written.
    """
    folder.mkdir(parents=True, exist_ok=True)
    topics: dict[str, _TopicCsv] = {}
    written = []
    for message in log.messages(None, in_time_order=False):
        name = _topic_file(message.topic)
        if message.topic not in topics:
            topics[message.topic] = _TopicCsv(folder / f"{name}.csv")
        out = topics[message.topic]
        row: dict[str, Any] = {"log_time_ns": message.log_time,
                               "publish_time_ns": message.publish_time,
                               "t_s": log.seconds(message.log_time)}
        series: dict[str, list[Any]] = {}
        _flatten(message.data, row, series)
        series_table = _series_rows(series) if series else None
        if series_table is not None:
            (folder / name).mkdir(exist_ok=True)
            path = folder / name / f"{out.rows:04d}.csv"
            _write_csv(path, *series_table)
            written.append(path)
            row["series"] = f"{name}/{path.name}"
        out.add(row)
    return [out.finish() for out in topics.values()] + written


def candump_line(publish_time: int, frame: dict[str, Any], channel: str) -> str:
    """Return one frame as a ``candump -L`` line: ``(seconds.micros) channel id#data``.

    The time is the frame's publish time: its own time stamp on the session clock plus the
    log's time origin (the same origin the log times use), rounded to the microsecond.
    """
    micros = (publish_time + 500) // 1000
    if frame["error"]:
        body = "20000080#"  # can-utils' error-frame id (CAN_ERR_FLAG | CAN_ERR_BUSERROR)
    else:
        ident = f"{frame['id']:08X}" if frame["extended"] else f"{frame['id']:03X}"
        body = f"{ident}#" + ("R" if frame["remote"] else bytes(frame["data"]).hex().upper())
    return f"({micros // 1_000_000}.{micros % 1_000_000:06d}) {channel} {body}"


def export_candump(log: SessionLogFile, path: Path, channel: str = "can0") -> int:
    """Write the raw frames of ``/can/rx`` and ``/can/tx`` as a candump log, sorted by time.

    Returns
    -------
    int
        Frames written.
    """
    # Lines, not decoded frames, are held for the sort: a tenth of the memory.
    lines = sorted(((m.publish_time, candump_line(m.publish_time, m.data, channel))
                    for m in log.messages(["/can/rx", "/can/tx"], in_time_order=False)),
                   key=lambda item: item[0])
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="ascii") as stream:
        stream.writelines(line + "\n" for _, line in lines)
    return len(lines)

