"""Taught routes and the route store: CSV ``t,j1,j2,j3`` files that survive restarts.

A route is what the encoders saw while the operator taught it, sampled at the feedback rate.
The store keeps each route as ``<name>.csv`` (the interchange format, readable by any tool)
with a ``<name>.json`` beside it for its provenance. Writes are atomic; a bad file or name
gets a one-line :class:`RouteError` and leaves the store as it was.
"""

from __future__ import annotations

import bisect
import csv
import io
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dbc.errors import ArmregError

CSV_HEADER = ("t", "j1", "j2", "j3")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class RouteError(ArmregError, ValueError):
    """A route, route file or route name that cannot be used; one line."""


@dataclass(frozen=True)
class Route:
    """A route in joint space.

    Attributes
    ----------
    name : str
        Name in the store.
    t : numpy.ndarray
        Times from the start of the route, s, strictly increasing.
    q : numpy.ndarray
        Joint angles, deg, shape (len(t), 3).
    info : dict
        Provenance: how it was taught, when, in which session.
    """

    name: str
    t: NDArray[np.float64]
    q: NDArray[np.float64]
    info: dict[str, Any] = field(default_factory=dict)
    _times: list[float] = field(init=False, repr=False, compare=False)
    _columns: list[list[float]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        check_name(self.name)
        if self.t.ndim != 1 or self.q.shape != (len(self.t), 3):
            raise RouteError(f"route {self.name}: t and q must have shapes (n,) and (n, 3)")
        if len(self.t) < 2:
            raise RouteError(f"route {self.name}: needs at least 2 samples")
        if not (np.isfinite(self.t).all() and np.isfinite(self.q).all()):
            raise RouteError(f"route {self.name}: non-finite value")
        if np.any(np.diff(self.t) <= 0):
            row = int(np.argmax(np.diff(self.t) <= 0)) + 2
            raise RouteError(f"route {self.name}: t must increase (sample {row})")
        # Plain floats for angle_at, made now rather than in the first cycle that asks.
        object.__setattr__(self, "_times", self.t.tolist())
        object.__setattr__(self, "_columns", self.q.T.tolist())

    @property
    def duration(self) -> float:
        """Length of the route, s."""
        return float(self.t[-1] - self.t[0])

    def angle_at(self, t: float, joint: int) -> float:
        """Return one joint's angle at time t, deg, as :meth:`at` does, in plain floats.

        For a playback, which asks it for every feedback sample.
        """
        times = self._times
        if t <= times[0]:
            return self._columns[joint][0]
        if t >= times[-1]:
            return self._columns[joint][-1]
        k = bisect.bisect_right(times, t) - 1
        column = self._columns[joint]
        w = (t - times[k]) / (times[k + 1] - times[k])
        return column[k] + w * (column[k + 1] - column[k])

    def at(self, t: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """Return the route's angles at time(s) t, linearly interpolated, held at the ends."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        return np.column_stack([np.interp(times, self.t, self.q[:, j]) for j in range(3)])

    def to_csv(self) -> str:
        """Return the route as CSV text ``t,j1,j2,j3``."""
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(CSV_HEADER)
        for t, row in zip(self.t, self.q, strict=True):
            writer.writerow([repr(float(t)), *(repr(float(v)) for v in row)])
        return out.getvalue()

    @classmethod
    def from_csv(cls, text: str, name: str, source: str,
                 info: dict[str, Any] | None = None) -> Route:
        """Parse CSV text ``t,j1,j2,j3``; ``source`` names the file in errors."""
        rows = list(csv.reader(io.StringIO(text)))
        if not rows or tuple(c.strip() for c in rows[0]) != CSV_HEADER:
            raise RouteError(f"{source}: header must be {','.join(CSV_HEADER)}")
        values: list[list[float]] = []
        for number, row in enumerate(rows[1:], start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise RouteError(f"{source}: row {number}: expected 4 values, got {len(row)}")
            try:
                parsed = [float(c) for c in row]
            except ValueError:
                raise RouteError(f"{source}: row {number}: not a number") from None
            if not all(math.isfinite(v) for v in parsed):
                raise RouteError(f"{source}: row {number}: non-finite value")
            if values and parsed[0] <= values[-1][0]:
                raise RouteError(f"{source}: row {number}: t must increase "
                                 f"({parsed[0]:g} after {values[-1][0]:g})")
            values.append(parsed)
        data = np.array(values, dtype=float).reshape(-1, 4)
        try:
            return cls(name, data[:, 0], data[:, 1:], dict(info or {}))
        except RouteError as exc:
            raise RouteError(f"{source}: {exc}") from None


def check_name(name: str) -> str:
    """Return a route name if it is usable as a file name, else raise RouteError."""
    if not _NAME.match(name):
        raise RouteError(f"route name {name!r}: use letters, digits, '_', '-', '.' "
                         "(at most 64, starting with a letter or digit)")
    return name


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RouteStore:
    """Routes kept in one folder.

    Parameters
    ----------
    folder : Path
        Where the routes live (created on first save).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def names(self) -> list[str]:
        """Return the stored route names, sorted."""
        if not self.folder.exists():
            return []
        return sorted(p.stem for p in self.folder.glob("*.csv"))

    def save(self, route: Route) -> Path:
        """Store a route (replacing one of the same name); return its CSV path."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"{route.name}.csv"
        _write_atomic(self.folder / f"{route.name}.json",
                      json.dumps(route.info, indent=2, sort_keys=True, default=str))
        _write_atomic(path, route.to_csv())
        return path

    def load(self, name: str) -> Route:
        """Read a stored route.

        Raises
        ------
        RouteError
            If there is no such route or its file is corrupt.
        """
        path = self.folder / f"{check_name(name)}.csv"
        if not path.exists():
            known = ", ".join(self.names()) or "none"
            raise RouteError(f"no route {name!r} in {self.folder} (stored: {known})")
        meta = path.with_suffix(".json")
        try:
            info = json.loads(meta.read_text(encoding="utf-8")) if meta.exists() else {}
        except json.JSONDecodeError as exc:
            raise RouteError(f"{meta}: not JSON: {exc.msg}") from None
        return Route.from_csv(path.read_text(encoding="utf-8"), name, str(path), info)

    def import_csv(self, path: Path, name: str) -> Route:
        """Read a CSV file and store it under a name; the store is unchanged on error."""
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise RouteError(f"{path}: cannot read: {exc.strerror}") from None
        route = Route.from_csv(text, check_name(name), str(path),
                               {"taught_by": "import", "file": str(path)})
        self.save(route)
        return route

    def export_csv(self, name: str, path: Path) -> None:
        """Write a stored route to a CSV file."""
        path.write_text(self.load(name).to_csv(), encoding="utf-8")
