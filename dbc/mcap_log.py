"""Crash-safe MCAP logs written off the caller's thread: JSON channels, ``.active``, 1 s flushes.

Both the supervisor's session log and the simulator's ground-truth log write through
:class:`McapLog`, so they share one set of conventions: JSON schema encoding with a titled
schema on every channel, log_time in nanoseconds since the Unix epoch, a flush at least once a
wall-clock second, and a file that gets its final name only when it was closed cleanly.

The caller (a control loop) only appends a small tuple to a bounded queue; a writer thread
serialises what is not serialised yet, packs the MCAP records, compresses the chunks, flushes
and finishes the file. The MCAP records are packed here (:class:`_ChunkWriter`) rather than
by ``mcap.writer.Writer``, whose per-message cost (a dataclass, a dozen calls and struct packs)
was as large as the JSON encoding; the summary records are still mcap's own classes, and the
files are read back by ``mcap.reader`` in the tests.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import orjson
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

ACTIVE_SUFFIX = ".active"

#: Longest wall-clock interval between flushes, s: a crash loses at most this much (plus what
#: waits in the queue, normally under one POLL_INTERVAL).
FLUSH_INTERVAL = 1.0
#: How often an idle writer thread looks at the queue and the flush clock, s. Short, because
#: what it finds it encodes holding the GIL: a real-time caller waking meanwhile waits for it.
POLL_INTERVAL = 0.005
#: Items the queue holds before a producer has to wait: about 20 s of a session's traffic at
#: the real rate (~4.6 k messages/s), a few MB of tuples.
QUEUE_LIMIT = 100_000
#: Uncompressed chunk size, bytes, at which a chunk is finished before the next flush.
CHUNK_SIZE = 1024 * 1024
#: Chunk compression of new logs (``zstd``, ``lz4`` or ``none``) and the zstd level: level 1
#: makes files ~8 % larger than level 3 for ~20 % less writer time, lz4 ~35 % larger, none 6x
#: (tools/bench_mcap.py --compression; docs/log-format.md).
COMPRESSION = "zstd"
ZSTD_LEVEL = 1
#: Items the writer handles between looks at the flush clock.
_BATCH = 2048

_MAGIC = b"\x89MCAP0\r\n"
#: A message record's opcode, body length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_ORJSON_OPTIONS = orjson.OPT_NON_STR_KEYS


class LogWriteError(RuntimeError):
    """The writer thread could not write the log (disk full, I/O error); it is incomplete.

    Raised by every call after the failure, and by :meth:`McapLog.close`; the ``.active``
    file keeps what was flushed before and can be salvaged.
    """


def encode_json(message: Any) -> bytes:
    """Return a message as compact JSON, refusing NaN and infinities as ``json`` does.

    orjson writes a non-finite float as ``null``; a message that contains ``null`` at all is
    therefore encoded again by ``json`` with ``allow_nan=False``, which raises ``ValueError``
    for a NaN or infinity (and otherwise only costs time on messages with a null). Types
    orjson does not take (numpy scalars, big integers) go through ``json`` too.

    Raises
    ------
    ValueError
        If the message holds a NaN or an infinity.
    TypeError
        If it is not JSON-serialisable.
    """
    try:
        data = orjson.dumps(message, option=_ORJSON_OPTIONS)
    except TypeError:
        return json.dumps(message, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if b"null" in data:
        json.dumps(message, allow_nan=False)
    return data


def _record_bytes(*records: McapRecord) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return bytes(builder.end())  # type: ignore[no-untyped-call]  # mcap leaves it unannotated


class _ChunkWriter:
    """One MCAP file: chunked, zstd-compressed, indexed, with a summary (writer thread only).

    The layout is what ``mcap.writer.Writer`` writes: schemas and channels inside the chunk of
    their first message, a message index per channel after each chunk, metadata and
    attachments between chunks, and on finish the summary (schemas, channels, statistics,
    chunk, attachment and metadata indexes, summary offsets) and the footer with its CRC.
    """

    def __init__(self, stream: IO[bytes], profile: str, library: str,
                 chunk_size: int = CHUNK_SIZE, compression: str = "zstd",
                 zstd_level: int | None = None) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = compression
        self._compress: Callable[[bytes], bytes]
        zstd_level = ZSTD_LEVEL if zstd_level is None else zstd_level
        if compression == "zstd":
            self._compress = zstandard.ZstdCompressor(level=zstd_level).compress
        elif compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]  # optional, for comparisons
            self._compress = lz4.frame.compress
        elif compression == "none":
            self._compress = bytes
        else:
            raise ValueError(f"unknown compression {compression!r} (zstd, lz4 or none)")
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._new_chunk()
        self._write(_MAGIC + _record_bytes(Header(profile=profile, library=library)))

    def _new_chunk(self) -> None:
        self._parts: list[bytes] = []
        self._size = 0
        self._index: dict[int, list[int]] = {}  # channel -> log time, offset, log time, …
        self._messages = 0
        self._chunk_start = 2**64
        self._chunk_end = 0

    def _write(self, data: bytes) -> None:
        self._stream.write(data)

    def add_schema(self, schema_id: int, name: str, data: bytes) -> None:
        """Add a JSON schema (its record goes into the current chunk)."""
        schema = Schema(id=schema_id, name=name, encoding="jsonschema", data=data)
        self._schemas.append(schema)
        self._add_to_chunk(_record_bytes(schema))

    def add_channel(self, channel_id: int, topic: str, schema_id: int) -> None:
        """Add a JSON channel (its record goes into the current chunk)."""
        channel = Channel(id=channel_id, topic=topic, message_encoding="json",
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._add_to_chunk(_record_bytes(channel))

    def _add_to_chunk(self, record: bytes) -> None:
        self._parts.append(record)
        self._size += len(record)

    def add_message(self, channel_id: int, log_time: int, publish_time: int,
                    data: bytes) -> None:
        """Add one message to the current chunk, finishing it when it is full.

        Parameters
        ----------
        channel_id : int
            A registered channel.
        log_time, publish_time : int
            ns since the Unix epoch.
        data : bytes
            The message, JSON.
        """
        offset = self._size
        self._parts.append(_MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(data),
                                              channel_id, 0, log_time, publish_time))
        self._parts.append(data)
        self._size = offset + _MESSAGE_HEAD.size + len(data)
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(log_time)
        index.append(offset)
        self._messages += 1
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if self._size >= self._chunk_size:
            self.finish_chunk()

    def finish_chunk(self) -> None:
        """Compress and write the current chunk and its message indexes (none if empty)."""
        if self._messages == 0:
            return  # schemas and channels wait for the chunk of their first message
        raw = b"".join(self._parts)
        compressed = self._compress(raw)
        start, end = self._chunk_start, self._chunk_end
        chunk_offset = self._stream.tell()
        chunk = _record_bytes(Chunk(
            compression=chunk_compression(self._compression), data=compressed,
            message_start_time=start, message_end_time=end,
            uncompressed_crc=zlib.crc32(raw), uncompressed_size=len(raw)))
        index_offset = chunk_offset + len(chunk)
        offsets: dict[int, int] = {}
        indexes = []
        position = index_offset
        for channel_id, flat in self._index.items():
            n = len(flat) // 2
            record = struct.pack(f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n, channel_id,
                                 16 * n, *flat)
            offsets[channel_id] = position
            position += len(record)
            indexes.append(record)
            self._counts[channel_id] = self._counts.get(channel_id, 0) + n
        self._write(chunk + b"".join(indexes))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=len(chunk), message_index_offsets=offsets,
            message_index_length=position - index_offset, compression=chunk_compression(
                self._compression), compressed_size=len(compressed),
            uncompressed_size=len(raw)))
        self._message_count += self._messages
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._new_chunk()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """Write a metadata record (between chunks)."""
        offset = self._stream.tell()
        record = _record_bytes(Metadata(name=name, metadata=values))
        self._write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record),
                                                    name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """Write an attachment record (between chunks)."""
        offset = self._stream.tell()
        record = _record_bytes(Attachment(create_time=create_time, log_time=log_time,
                                          name=name, media_type=media_type, data=data))
        self._write(record)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=len(record), create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    def flush(self) -> None:
        """Finish the chunk in progress and hand everything to the operating system."""
        self.finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Write the last chunk, the data end, the summary and the footer (as mcap does)."""
        self.finish_chunk()
        self._write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._stream.tell()
        groups: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, _record_bytes(*self._schemas)),
            (Opcode.CHANNEL, _record_bytes(*self._channels)),
            (Opcode.STATISTICS, _record_bytes(Statistics(
                attachment_count=len(self._attachment_indexes),
                channel_count=len(self._channels), channel_message_counts=self._counts,
                chunk_count=len(self._chunk_indexes), message_count=self._message_count,
                message_end_time=self._end_time, message_start_time=self._start_time or 0,
                metadata_count=len(self._metadata_indexes),
                schema_count=len(self._schemas)))),
            (Opcode.CHUNK_INDEX, _record_bytes(*self._chunk_indexes)),
            (Opcode.ATTACHMENT_INDEX, _record_bytes(*self._attachment_indexes)),
            (Opcode.METADATA_INDEX, _record_bytes(*self._metadata_indexes)),
        ]
        offsets = []
        position = summary_start
        for opcode, data in groups:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=position,
                                         group_length=len(data)))
            position += len(data)
        summary = b"".join(data for _, data in groups) + _record_bytes(*offsets)
        # The footer's CRC covers the summary and the footer up to the CRC field itself.
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                     position), zlib.crc32(summary))
        self._write(summary + _record_bytes(Footer(summary_start=summary_start,
                                                   summary_offset_start=position,
                                                   summary_crc=crc)) + _MAGIC)
        self._stream.flush()


def chunk_compression(name: str) -> str:
    """Return the MCAP compression field for a compression choice (``none`` is empty)."""
    return "" if name == "none" else name


#: A queue item: channel id (0 for an operation on the file), log time and publish time on
#: the caller's clock (s; publish None for the log time), an encoder or None, the payload.
#: For channel 0 the encoder is called with the file writer and the payload.
Item = tuple[int, float, float | None, Callable[..., Any] | None, Any]


class McapLog:
    """An MCAP file being written by a background thread.

    Every call returns after appending to a bounded queue; serialisation of deferred
    payloads, record packing, compression, flushing (every :data:`FLUSH_INTERVAL` of wall
    time) and finishing run on the writer thread. Messages land in the file in call order.

    When the writer falls behind by :data:`QUEUE_LIMIT` items the caller waits (polling each
    ms) until the queue is half empty: a machine's log must not lose messages silently, and a
    virtual-time run must never drop any; the waits are counted in :attr:`stalls` and
    :attr:`stalled_s`. A failure of the writer (disk full) is raised as
    :class:`LogWriteError` by the next call and by :meth:`close`.

    Parameters
    ----------
    path : Path
        Final path (``….mcap``); data goes to ``path + ".active"`` until :meth:`close`.
    time_origin_ns : int or None
        Unix time, ns, that the caller's time 0 stands for; the wall clock now when None.
    profile : str
        MCAP profile string.
    queue_limit : int
        Items queued before a caller waits.
    compression : str or None
        ``zstd``, ``lz4`` or ``none``; :data:`COMPRESSION` when None.
    chunk_size : int
        Uncompressed bytes at which a chunk is finished before the next flush.
    """

    def __init__(self, path: Path, time_origin_ns: int | None = None, profile: str = "",
                 queue_limit: int = QUEUE_LIMIT, compression: str | None = None,
                 chunk_size: int = CHUNK_SIZE) -> None:
        self.path = path
        self.active_path = path.with_name(path.name + ACTIVE_SUFFIX)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.time_origin_ns = time.time_ns() if time_origin_ns is None else time_origin_ns
        self._stream: IO[bytes] = open(self.active_path, "wb")  # noqa: SIM115 - closed by the writer
        self._file = _ChunkWriter(self._stream, profile, "armreg", chunk_size=chunk_size,
                                  compression=compression or COMPRESSION)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._register = threading.Lock()
        self._queue: deque[Item] = deque()
        self._limit = queue_limit
        self._failure: BaseException | None = None
        self._closing = False
        self._closed = False
        # _wake: close() or a held-up caller wakes an idle writer; _room: the writer tells a
        # held-up caller it has made progress.
        self._wake = threading.Event()
        self._room = threading.Event()
        self._stalled = False
        #: Times a caller had to wait for the writer, and for how long in all, s.
        self.stalls = 0
        self.stalled_s = 0.0
        self._thread = threading.Thread(target=self._run, name=f"mcap-writer {path.name}",
                                        daemon=True)
        self._thread.start()

    # -- the caller's side -------------------------------------------------------------------

    def stamp(self, seconds: float) -> int:
        """Return the log time, ns since the Unix epoch, of a time on the caller's clock, s."""
        return self.time_origin_ns + round(seconds * 1e9)

    def channel(self, topic: str, schema: dict[str, Any]) -> int:
        """Register a JSON channel once (its schema needs a ``title``); return its id."""
        channel_id = self._channels.get(topic)
        if channel_id is None:
            with self._register:
                channel_id = self._channels.get(topic)
                if channel_id is None:
                    name = str(schema["title"])
                    schema_id = self._schemas.get(name)
                    if schema_id is None:
                        schema_id = self._schemas[name] = len(self._schemas) + 1
                        self._put((0, 0.0, None, _add_schema,
                                   (schema_id, name, json.dumps(schema).encode("utf-8"))))
                    channel_id = len(self._channels) + 1
                    self._put((0, 0.0, None, _add_channel, (channel_id, topic, schema_id)))
                    self._channels[topic] = channel_id
        return channel_id

    def write(self, topic: str, schema: dict[str, Any], seconds: float, message: dict[str, Any],
              publish_seconds: float | None = None) -> None:
        """Write one message (encoded to JSON now, so later changes to it are not logged).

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

        Raises
        ------
        ValueError
            If the message holds a NaN or an infinity (nothing is logged).
        LogWriteError
            If the writer thread has failed.
        """
        self._put((self.channel(topic, schema), seconds, publish_seconds, None,
                   encode_json(message)))

    def write_deferred(self, channel_id: int, seconds: float, publish_seconds: float | None,
                       encode: Callable[[Any], bytes], payload: Any) -> None:
        """Queue a message whose JSON the writer thread makes: ``encode(payload)``.

        For the hot paths (raw frames): the caller passes immutable primitives, so nothing
        but a tuple is built on its thread. ``encode`` must not raise for a valid payload;
        if it does, the log fails as on an I/O error.

        Parameters
        ----------
        channel_id : int
            From :meth:`channel`.
        seconds, publish_seconds : float, float or None
            Log and publish time, s on the caller's clock (publish None: the log time).
        encode : callable
            Payload to JSON bytes, run on the writer thread.
        payload : object
            Immutable (a tuple of numbers, strings, bytes).
        """
        # _put, inlined: this is the call a control loop makes most.
        if self._failure is not None or self._closing:
            self._raise_unusable()
        queue = self._queue
        queue.append((channel_id, seconds, publish_seconds, encode, payload))
        if len(queue) >= self._limit:
            self._wait_for_room()

    def metadata(self, name: str, values: dict[str, str]) -> None:
        """Write a metadata record."""
        self._put((0, 0.0, None, _add_metadata, (name, dict(values))))

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        """Attach a file (e.g. the DBC)."""
        now = time.time_ns()
        self._put((0, 0.0, None, _add_attachment, (now, now, name, media_type, bytes(data))))

    def _put(self, item: Item) -> None:
        if self._failure is not None or self._closing:
            self._raise_unusable()
        queue = self._queue
        queue.append(item)
        if len(queue) >= self._limit:
            self._wait_for_room()

    def _wait_for_room(self) -> None:
        """Wait until the writer has emptied half the queue (or has failed)."""
        started = time.monotonic()
        self.stalls += 1
        self._stalled = True
        while len(self._queue) > self._limit // 2 and self._failure is None:
            self._room.clear()
            self._wake.set()  # the writer may be idling between polls
            self._room.wait(POLL_INTERVAL)
        self._stalled = False
        self.stalled_s += time.monotonic() - started
        if self._failure is not None:
            self._raise_unusable()

    def _raise_unusable(self) -> None:
        if self._failure is not None:
            raise LogWriteError(f"{self.active_path} could not be written: "
                                f"{self._failure}") from self._failure
        raise LogWriteError(f"{self.path} is closed")

    def close(self) -> Path:
        """Drain the queue, finish the file and give it its final name; return that path.

        Idempotent. Raises :class:`LogWriteError` (every time) if the writer failed; the
        ``.active`` file then keeps what was flushed and can be salvaged.
        """
        if not self._closed:
            self._closed = True
            self._closing = True
            self._wake.set()
            self._thread.join()
            if self._failure is None:
                self.active_path.replace(self.path)
        if self._failure is not None:
            self._raise_unusable()
        return self.path

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the writer thread -------------------------------------------------------------------

    def _run(self) -> None:
        queue, file, origin = self._queue, self._file, self.time_origin_ns
        add, pop = file.add_message, queue.popleft
        last_flush = time.monotonic()
        try:
            while True:
                for _ in range(min(len(queue), _BATCH)):
                    channel_id, seconds, publish, encode, payload = pop()
                    if channel_id == 0:
                        assert encode is not None
                        encode(file, payload)
                        continue
                    log_time = origin + round(seconds * 1e9)
                    add(channel_id, log_time, log_time if publish is None
                        else origin + round(publish * 1e9),
                        payload if encode is None else encode(payload))
                if self._stalled:
                    self._room.set()
                now = time.monotonic()
                if now - last_flush >= FLUSH_INTERVAL:
                    file.flush()
                    last_flush = now
                if not queue:
                    if self._closing:
                        break
                    self._wake.wait(POLL_INTERVAL)
                    self._wake.clear()
            file.finish()
            self._stream.close()
        except BaseException as exc:  # any failure must reach the caller
            self._failure = exc
            queue.clear()  # nothing more can be written; free the memory and any waiter
            self._room.set()
            with contextlib.suppress(OSError):  # the error that matters is the first one
                self._stream.close()


def _add_schema(file: _ChunkWriter, args: tuple[int, str, bytes]) -> None:
    file.add_schema(*args)


def _add_channel(file: _ChunkWriter, args: tuple[int, str, int]) -> None:
    file.add_channel(*args)


def _add_metadata(file: _ChunkWriter, args: tuple[str, dict[str, str]]) -> None:
    file.add_metadata(*args)


def _add_attachment(file: _ChunkWriter, args: tuple[int, int, str, str, bytes]) -> None:
    file.add_attachment(*args)


def finite(value: float) -> float:
    """Return a float unchanged, or raise ``ValueError`` for a NaN or infinity (not JSON)."""
    if not math.isfinite(value):
        raise ValueError(f"Out of range float values are not JSON compliant: {value!r}")
    return value


__all__ = ["ACTIVE_SUFFIX", "FLUSH_INTERVAL", "LogWriteError", "McapLog", "encode_json",
           "finite"]
