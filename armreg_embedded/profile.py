"""The profile file: each joint's identified model and designed gains, with their provenance.

A profile is JSON, written atomically (temporary file, then rename), so a crash or a refused
phase never leaves a half-written or changed profile behind. Loading checks every value and
fails with one line naming the file, the joint and the key.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dbc.errors import ArmregError
from dbc.typechecking import NodeId

PROFILE_FORMAT = "armreg-profile"
PROFILE_VERSION = 1

#: Model keys, all finite numbers (K, a > 0; the rest >= 0).
MODEL_KEYS = ("K", "a", "coulomb", "K_std", "a_std", "coulomb_std")
#: Gain keys: the drive parameters a design downloads, in download order (the loop rate
#: first, the rest is checked against it).
GAIN_KEYS = ("loop_rate", "kp", "ki", "kd", "setpoint_weight_p", "setpoint_weight_d",
             "derivative_filter", "stop_gain")


class ProfileError(ArmregError, ValueError):
    """A profile file that cannot be used; the message is one line."""


@dataclass(frozen=True)
class JointRecord:
    """What the profile holds for one joint.

    Attributes
    ----------
    model : dict or None
        ``K`` [deg/s² per V], ``a`` [1/s], ``coulomb`` [V] and their uncertainties, with
        ``provenance`` (session, date, fit quality) and the fit's detail.
    gains : dict or None
        The drive parameters of the design (``kp`` [V/deg], ``ki`` [V/(deg s)], ``kd``
        [V s/deg], set-point weights, ``derivative_filter`` [s], ``loop_rate`` [Hz]) with the
        spec, its verification and provenance.
    """

    model: dict[str, Any] | None = None
    gains: dict[str, Any] | None = None


@dataclass(frozen=True)
class Profile:
    """Models and gains of every joint of one arm."""

    joints: dict[NodeId, JointRecord] = field(default_factory=dict)

    def model(self, node: NodeId) -> dict[str, Any] | None:
        """Return the model record of a joint, or None."""
        record = self.joints.get(node)
        return record.model if record else None

    def gains(self, node: NodeId) -> dict[str, Any] | None:
        """Return the gains record of a joint, or None."""
        record = self.joints.get(node)
        return record.gains if record else None

    def with_model(self, node: NodeId, model: dict[str, Any]) -> Profile:
        """Return a profile with a joint's model replaced; its old gains no longer apply."""
        _check_numbers(model, MODEL_KEYS, f"joint {node} model")
        return Profile({**self.joints, node: JointRecord(model, None)})

    def with_gains(self, node: NodeId, gains: dict[str, Any]) -> Profile:
        """Return a profile with a joint's gains replaced."""
        _check_numbers(gains, GAIN_KEYS, f"joint {node} gains")
        return Profile({**self.joints, node: JointRecord(self.model(node), gains)})

    def to_json(self) -> dict[str, Any]:
        """Return the profile as the JSON document written to disk."""
        return {"format": PROFILE_FORMAT, "version": PROFILE_VERSION,
                "joints": {str(n): {"model": r.model, "gains": r.gains}
                           for n, r in sorted(self.joints.items())}}

    def save(self, path: Path) -> None:
        """Write the profile atomically."""
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as stream:
                json.dump(self.to_json(), stream, indent=2, sort_keys=True, allow_nan=False)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: Path) -> Profile:
        """Read and check a profile file.

        Raises
        ------
        ProfileError
            With one line naming the file and what is wrong.
        """
        try:
            document = json.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ProfileError(f"{path}: cannot read: {exc.strerror}") from None
        except json.JSONDecodeError as exc:
            raise ProfileError(f"{path}: not JSON: {exc.msg} (line {exc.lineno})") from None
        try:
            return cls._from_json(document)
        except ProfileError as exc:
            raise ProfileError(f"{path}: {exc}") from None

    @classmethod
    def load_or_empty(cls, path: Path) -> Profile:
        """Read a profile, or return an empty one if the file does not exist yet."""
        return cls.load(path) if path.exists() else cls()

    @classmethod
    def _from_json(cls, document: Any) -> Profile:
        if not isinstance(document, dict) or document.get("format") != PROFILE_FORMAT:
            raise ProfileError(f"not an {PROFILE_FORMAT} file")
        if document.get("version") != PROFILE_VERSION:
            raise ProfileError(f"version {document.get('version')!r}, expected {PROFILE_VERSION}")
        joints = document.get("joints")
        if not isinstance(joints, dict):
            raise ProfileError("'joints' must be an object")
        records: dict[NodeId, JointRecord] = {}
        for key, entry in joints.items():
            if not key.isdigit() or not isinstance(entry, dict):
                raise ProfileError(f"joint {key!r} is not a node id with an object")
            node = int(key)
            model, gains = entry.get("model"), entry.get("gains")
            if model is not None:
                _check_numbers(model, MODEL_KEYS, f"joint {node} model")
            if gains is not None:
                _check_numbers(gains, GAIN_KEYS, f"joint {node} gains")
            records[node] = JointRecord(model, gains)
        return cls(records)


def _check_numbers(record: Any, keys: tuple[str, ...], where: str) -> None:
    if not isinstance(record, dict):
        raise ProfileError(f"{where} must be an object")
    for key in keys:
        value = record.get(key)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProfileError(f"{where}: {key} must be a number, got {value!r}")
        if not math.isfinite(value) or value < 0 or (key in ("K", "a", "loop_rate")
                                                     and value <= 0):
            raise ProfileError(f"{where}: {key} = {value!r} is out of range")
