"""Reading the user's files that are read whole, and writing the stored ones durably.

The files read whole are the plant, the arm model, the hand route, the profile and the
routes; the profile and the routes are also written, whole or not at all (`write_atomic`).
Each kind has a size cap: a file beyond it (a log given as a plant, a disk image, a sparse
file) is refused before any of it is read, instead of filling memory. Each refusal is the file
kind's :class:`~dbc.errors.ArmregError` with one line naming the file.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

from dbc.errors import ArmregError

MIB = 1024 * 1024
"""Bytes in a mebibyte, for the size caps."""


def check_size(path: Path, label: str, max_bytes: int, kind: str,
               error: type[ArmregError]) -> None:
    """Refuse a file larger than ``max_bytes`` unread (one that another library reads whole).

    Parameters
    ----------
    path : pathlib.Path
        The file.
    label : str
        How messages name it (its path, or what it is for a built-in file).
    max_bytes : int
        The most the file may hold, bytes.
    kind : str
        What the file is, for the message ("a plant file").
    error : type
        The ArmregError subclass of the file's kind.

    Raises
    ------
    ArmregError
        ``error``, one line ``label: …``: the file cannot be stat'ed (``cannot read: …``) or
        holds more than ``max_bytes``.
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise error(f"{label}: cannot read: {exc.strerror or exc}") from None
    if size > max_bytes:
        raise error(_too_large(label, max_bytes, kind))


def read_text(path: Path, label: str, max_bytes: int, kind: str,
              error: type[ArmregError]) -> str:
    """Return the text of a file, refused if it cannot be read, is too large or not UTF-8.

    The parameters are :func:`check_size`'s.

    Returns
    -------
    str
        The file's text, line ends as they are.

    Raises
    ------
    ArmregError
        ``error``, one line ``label: …``: the file cannot be read (``cannot read: …``), holds
        more than ``max_bytes`` or is not UTF-8 text.
    """
    check_size(path, label, max_bytes, kind, error)
    try:
        with path.open("rb") as stream:
            # A file is read whole, as it said it is small enough (read(n) would allocate n
            # bytes); a device or a pipe says nothing of its size: one byte past the cap.
            regular = stat.S_ISREG(os.fstat(stream.fileno()).st_mode)
            data = stream.read() if regular else stream.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"{label}: cannot read: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise error(_too_large(label, max_bytes, kind))
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{label}: cannot read: not UTF-8 text (byte {data[exc.start]:#04x} at "
                    f"offset {exc.start})") from None


def _too_large(label: str, max_bytes: int, kind: str) -> str:
    return f"{label}: too large for {kind} (more than {max_bytes} bytes)"


def read_json(path: Path, label: str, max_bytes: int, kind: str,
              error: type[ArmregError]) -> Any:
    """Return the JSON document of a file, refused as :func:`read_text` does or if not JSON.

    Raises
    ------
    ArmregError
        ``error``, one line ``label: …``: as :func:`read_text`, or ``not JSON: …``.
    """
    text = read_text(path, label, max_bytes, kind, error)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{label}: not JSON: {exc.msg} (line {exc.lineno})") from None
    except RecursionError:  # "[[[[…": Python's parser recurses per level
        raise error(f"{label}: not JSON: nested too deeply") from None


def check_last_line_ends(text: str, label: str, error: type[ArmregError]) -> None:
    """Refuse a text of rows whose last row has no line end: a file cut short.

    A cut inside the last number leaves a row that still parses, as another angle (``40.5``
    cut to ``4``): the arm would be sent there. Every writer of these files ends each row.

    Raises
    ------
    ArmregError
        ``error``, one line naming ``label`` and the row.
    """
    if text and not text.endswith(("\n", "\r")):
        raise error(f"{label}: row {len(text.splitlines())} has no line end: the file looks "
                    "truncated (a whole file ends with a newline)")


def write_atomic(path: Path, text: str) -> None:
    """Replace the file at ``path`` by ``text``: afterwards it holds the old text or the new.

    The text goes to a temporary file beside it, which is flushed to the disk and renamed over
    the old one; the folder is flushed too, so that the rename itself survives a power cut
    (a taught route or a tuned profile is an operator's morning). The folder is made if need
    be; on any failure the temporary file is removed and the old file is as it was.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
