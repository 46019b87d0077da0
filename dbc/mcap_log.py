"""Crash-safe MCAP writing: JSON channels, written as ``.mcap.active``, flushed every second.

Both the supervisor's session log and the simulator's ground-truth log write through
:class:`McapLog`, so they share one set of conventions: JSON schema encoding with a titled
schema on every channel, log_time in nanoseconds since the Unix epoch, at most one second of
data in memory, and a file that gets its final name only when it was closed cleanly.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import IO, Any

from mcap.writer import Writer

ACTIVE_SUFFIX = ".active"

#: Longest wall-clock interval between flushes, s: a crash loses at most this much.
FLUSH_INTERVAL = 1.0


class McapLog:
    """An MCAP file being written.

    Parameters
    ----------
    path : Path
        Final path (``….mcap``); data goes to ``path + ".active"`` until :meth:`close`.
    time_origin_ns : int or None
        Unix time, ns, that the caller's time 0 stands for; the wall clock now when None.
    profile : str
        MCAP profile string.
    """

    def __init__(self, path: Path, time_origin_ns: int | None = None, profile: str = "") -> None:
        self.path = path
        self.active_path = path.with_name(path.name + ACTIVE_SUFFIX)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.time_origin_ns = time.time_ns() if time_origin_ns is None else time_origin_ns
        self._stream: IO[bytes] = open(self.active_path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream)
        self._writer.start(profile=profile, library="armreg")
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    def stamp(self, seconds: float) -> int:
        """Return the log time, ns since the Unix epoch, of a time on the caller's clock, s."""
        return self.time_origin_ns + round(seconds * 1e9)

    def channel(self, topic: str, schema: dict[str, Any]) -> int:
        """Register a JSON channel once (its schema needs a ``title``); return its id."""
        channel_id = self._channels.get(topic)
        if channel_id is None:
            schema_id = self._writer.register_schema(
                name=str(schema["title"]), encoding="jsonschema",
                data=json.dumps(schema).encode("utf-8"))
            channel_id = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id)
            self._channels[topic] = channel_id
        return channel_id

    def write(self, topic: str, schema: dict[str, Any], seconds: float, message: dict[str, Any],
              publish_seconds: float | None = None) -> None:
        """Write one message.

        Parameters
        ----------
        topic : str
            Channel topic, e.g. ``/joint/1/state``.
        schema : dict
            JSON schema of the channel (used the first time the topic is written).
        seconds : float
            When it was logged, s on the caller's clock.
        message : dict
            The message, JSON-serialisable.
        publish_seconds : float or None
            When it was produced (e.g. a frame's bus time stamp), s; ``seconds`` if None.
        """
        channel_id = self.channel(topic, schema)
        log_time = self.stamp(seconds)
        publish_time = log_time if publish_seconds is None else self.stamp(publish_seconds)
        self._writer.add_message(channel_id=channel_id, log_time=log_time,
                                 data=json.dumps(message, allow_nan=False).encode("utf-8"),
                                 publish_time=publish_time)
        self._maybe_flush()

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """Write a metadata record."""
        self._writer.add_metadata(name, values)

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        """Attach a file (e.g. the DBC)."""
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now, name=name,
                                    media_type=media_type, data=data)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_INTERVAL:
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
            self._last_flush = now

    def close(self) -> Path:
        """Finish the file and give it its final name (idempotent); return that path."""
        if not self._closed:
            self._closed = True
            self._writer.finish()  # type: ignore[no-untyped-call]
            self._stream.close()
            self.active_path.replace(self.path)
        return self.path

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
