"""Joint physics of the simulated arm and the plant file (TOML) that parameterises it."""

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any, TypeVar

DEFAULT_PLANT_RESOURCE = "default_plant.toml"
"""Name of the packaged default plant file inside the ``firmware_sim`` package."""

NODE_ID_RANGE = range(1, 16)
"""CAN node ids a drive may use (4 bits, 0 reserved for broadcast)."""


class PlantFileError(ValueError):
    """A plant file that cannot be read or is invalid; the message is one line naming the key."""


@dataclass(frozen=True)
class JointConfig:
    """Physical parameters of one joint: the model ``K/(s(s+a))`` plus its non-idealities.

    The field names are the fixed keys of a ``[[joint]]`` table in the plant file.

    Parameters
    ----------
    node_id : int
        CAN node id of the joint's drive, 1..15.
    K : float
        Gain from volts to angular acceleration [deg/s^2 per V], > 0.
    a : float
        Viscous pole [1/s], >= 0 (0 is a pure double integrator).
    coulomb : float
        Coulomb (and static) friction as an equivalent drive voltage [V], >= 0.
    v_max : float
        Supply voltage; the amplifier output is clipped to +-v_max [V], > 0.
    counts_per_rev : int
        Encoder counts per output-shaft turn (quadrature and gear included), > 0.
    min_deg, max_deg : float
        Hard mechanical stops [deg], min_deg < max_deg.

    Raises
    ------
    ValueError
        If a value is out of range; the message starts with the offending key.
    """

    node_id: int
    K: float
    a: float
    coulomb: float
    v_max: float
    counts_per_rev: int
    min_deg: float
    max_deg: float

    def __post_init__(self) -> None:
        if self.node_id not in NODE_ID_RANGE:
            raise ValueError(f"node_id must be in 1..15, got {self.node_id!r}")
        _require_finite(self, ("K", "a", "coulomb", "v_max", "min_deg", "max_deg"))
        if self.K <= 0:
            raise ValueError(f"K must be > 0, got {self.K!r}")
        if self.a < 0:
            raise ValueError(f"a must be >= 0, got {self.a!r}")
        if self.coulomb < 0:
            raise ValueError(f"coulomb must be >= 0, got {self.coulomb!r}")
        if self.v_max <= 0:
            raise ValueError(f"v_max must be > 0, got {self.v_max!r}")
        if self.counts_per_rev <= 0:
            raise ValueError(f"counts_per_rev must be > 0, got {self.counts_per_rev!r}")
        if self.min_deg >= self.max_deg:
            raise ValueError(f"min_deg must be < max_deg, got {self.min_deg!r} >= {self.max_deg!r}")


@dataclass(frozen=True)
class HandConfig:
    """Spring-damper coupling between the simulated operator's hand and a joint.

    The hand pushes ``stiffness*(q_hand - angle) + damping*(v_hand - velocity)``,
    clipped to +-max_volts, in volts-equivalent (what the drive would have to output
    to produce the same torque). Keys of the optional ``[hand]`` table.

    Parameters
    ----------
    stiffness : float
        Spring constant [V/deg], > 0.
    damping : float
        Damper constant [V*s/deg], >= 0.
    max_volts : float
        The most a person pushes [V equivalent], > 0.

    Raises
    ------
    ValueError
        If a value is out of range; the message starts with the offending key.

    Notes
    -----
    Defaults, for the paper's joints (K = 189, 569, 74 deg/s^2/V; a = 24, 36, 14 1/s).

    *Lag of a free joint* (drive output 0 V) behind a hand moving at constant speed w:
    in steady state the joint also moves at w, so the damper sees no relative speed and
    the spring alone supplies the viscous and Coulomb loss,
    ``K*stiffness*lag = a*w + K*coulomb``, i.e. ``lag = (a*w/K + coulomb)/stiffness``.
    At w = 60 deg/s, a*w/K = 7.6, 3.8, 11.4 V; ``stiffness = 5 V/deg`` gives a lag of
    1.5, 0.8 and 2.3 deg.

    *Damping*: the lag obeys ``e'' + (a + K*damping) e' + K*stiffness e = q_hand'' +
    a*q_hand' + K*friction``, damping ratio ``(a + K*damping)/(2*sqrt(K*stiffness))``;
    ``damping = 0.15 V*s/deg`` gives 0.85, 1.13 and 0.65, so the arm follows without ringing.

    *Force bound*: the slowest joint needs 11.4 V at 60 deg/s plus about 2 V to accelerate
    a 60 deg/s minimum-jerk stroke (148 deg/s^2 / K3); ``max_volts = 20 V`` leaves margin
    for that, while a joint held by a position gain Kp [V/deg] gives way only about
    ``max_volts/Kp`` (0.2 deg at Kp = 100 V/deg), as a person cannot overpower a servo.
    """

    stiffness: float = 5.0
    damping: float = 0.15
    max_volts: float = 20.0

    def __post_init__(self) -> None:
        _require_finite(self, ("stiffness", "damping", "max_volts"))
        if self.stiffness <= 0:
            raise ValueError(f"stiffness must be > 0, got {self.stiffness!r}")
        if self.damping < 0:
            raise ValueError(f"damping must be >= 0, got {self.damping!r}")
        if self.max_volts <= 0:
            raise ValueError(f"max_volts must be > 0, got {self.max_volts!r}")


@dataclass(frozen=True)
class PlantConfig:
    """The whole simulated arm: its joints, the operator's hand and where it came from.

    Parameters
    ----------
    joints : tuple of JointConfig
        At least one joint, node ids unique, in file order.
    hand : HandConfig
        Hand coupling used during lead-through.
    source : str
        Path of the plant file, or ``"built-in"`` for the packaged default.

    Raises
    ------
    ValueError
        If there are no joints or two joints share a node id.
    """

    joints: tuple[JointConfig, ...]
    hand: HandConfig
    source: str

    def __post_init__(self) -> None:
        if not self.joints:
            raise ValueError("no [[joint]] tables: a plant needs at least one joint")
        first_index: dict[int, int] = {}
        for index, joint in enumerate(self.joints, start=1):
            earlier = first_index.setdefault(joint.node_id, index)
            if earlier != index:
                raise ValueError(
                    f"joint {index} (node {joint.node_id}): node_id {joint.node_id} "
                    f"is already used by joint {earlier}"
                )


def _require_finite(config: object, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first of ``names`` whose value is NaN or infinite."""
    for name in names:
        value = getattr(config, name)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")


_Config = TypeVar("_Config", JointConfig, HandConfig)


def _describe(value: object) -> str:
    """Type and value of a TOML value, for error messages."""
    return f"{type(value).__name__} {value!r}"


def _check_keys(table: dict[str, Any], allowed: list[str], required: list[str]) -> None:
    """Reject unknown and missing keys of a TOML table, naming them."""
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ValueError(
            f"unknown key(s) {', '.join(map(repr, unknown))} "
            f"(allowed: {', '.join(map(repr, allowed))})"
        )
    missing = [key for key in required if key not in table]
    if missing:
        raise ValueError(f"missing key(s) {', '.join(map(repr, missing))}")


def _config_from_table(config_type: type[_Config], table: object) -> _Config:
    """Build a config dataclass from a TOML table; fields without a default are required."""
    if not isinstance(table, dict):
        raise ValueError(f"must be a table, got {_describe(table)}")
    fields = {field.name: field for field in dataclasses.fields(config_type)}
    _check_keys(
        table,
        allowed=list(fields),
        required=[name for name, field in fields.items() if field.default is dataclasses.MISSING],
    )
    values: dict[str, Any] = {}
    for key, value in table.items():
        wants_int = fields[key].type is int
        # bool is an int subclass in Python, but `K = true` is a typo, not a gain.
        if isinstance(value, bool) or not isinstance(value, int if wants_int else (int, float)):
            kind = "an integer" if wants_int else "a number"
            raise ValueError(f"{key} must be {kind}, got {_describe(value)}")
        values[key] = value if wants_int else float(value)
    return config_type(**values)


def _joint_label(index: int, table: object) -> str:
    """``joint 2 (node 2)`` when the table has a usable node_id, else ``joint 2``."""
    node = table.get("node_id") if isinstance(table, dict) else None
    if isinstance(node, int) and not isinstance(node, bool):
        return f"joint {index} (node {node})"
    return f"joint {index}"


def load_plant(path: Path | None = None) -> PlantConfig:
    """Read and validate a plant file.

    Parameters
    ----------
    path : pathlib.Path or None
        TOML plant file with ``[[joint]]`` tables (all keys of `JointConfig` required) and
        an optional ``[hand]`` table (keys of `HandConfig`, each optional). None reads the
        packaged ``default_plant.toml``.

    Returns
    -------
    PlantConfig
        The validated plant; ``source`` is the path, or ``"built-in"``.

    Raises
    ------
    PlantFileError
        If the file cannot be read, is not TOML, or any value is missing, of the wrong
        type or out of range. The message is one line naming the file, the joint (index
        in the file and node id) and the key, e.g.
        ``plant.toml: joint 2 (node 2): K must be > 0, got -3``.
    """
    plant_file: Traversable
    if path is None:
        source, label = "built-in", f"built-in {DEFAULT_PLANT_RESOURCE}"
        plant_file = resources.files("firmware_sim").joinpath(DEFAULT_PLANT_RESOURCE)
    else:
        source = label = str(path)
        plant_file = path
    try:
        document = tomllib.loads(plant_file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise PlantFileError(f"{label}: cannot read: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise PlantFileError(f"{label}: invalid TOML: {exc}") from exc

    try:
        _check_keys(document, allowed=["joint", "hand"], required=[])
    except ValueError as exc:
        raise PlantFileError(f"{label}: {exc}") from None
    joint_tables = document.get("joint", [])
    if not isinstance(joint_tables, list):
        raise PlantFileError(
            f"{label}: joint must be an array of tables ([[joint]]), got {_describe(joint_tables)}"
        )
    joints = []
    for index, table in enumerate(joint_tables, start=1):
        try:
            joints.append(_config_from_table(JointConfig, table))
        except ValueError as exc:
            raise PlantFileError(f"{label}: {_joint_label(index, table)}: {exc}") from None
    try:
        hand = _config_from_table(HandConfig, document.get("hand", {}))
    except ValueError as exc:
        raise PlantFileError(f"{label}: hand: {exc}") from None
    try:
        return PlantConfig(joints=tuple(joints), hand=hand, source=source)
    except ValueError as exc:
        raise PlantFileError(f"{label}: {exc}") from None


# Below this dimensionless decay x = a*t, g2 = (t - (1 - e^{-x})/a)/a cancels badly; its
# Taylor series, cut after x^5 (error < x^6/20000 relative), is exact to float rounding
# there and also covers a == 0.
_SERIES_LIMIT = 1e-2


def _zoh_coefficients(a: float, t: float) -> tuple[float, float, float]:
    """Exact zero-order-hold response of ``w' = -a w + acc`` over ``t`` seconds.

    Returns ``(decay, g1, g2)`` such that, with constant acceleration input ``acc``,
    ``w(t) = decay*w0 + g1*acc`` and ``theta(t) = theta0 + g1*w0 + g2*acc``, where
    ``decay = e^{-at}``, ``g1 = (1 - e^{-at})/a`` and ``g2 = (t - g1)/a``
    (``t`` and ``t^2/2`` in the limit a -> 0).
    """
    x = a * t
    decay = math.exp(-x)
    g1 = -math.expm1(-x) / a if a > 0 else t
    if x < _SERIES_LIMIT:
        g2 = t * t * (1 / 2 - x * (1 / 6 - x * (1 / 24 - x * (1 / 120 - x * (1 / 720 - x / 5040)))))
    else:
        g2 = (t - g1) / a
    return decay, g1, g2


class JointPhysics:
    """One simulated joint, from drive output voltage to joint angle.

    ``theta'' = -a theta' + K (u_sat + u_ext - friction)`` [deg, deg/s, deg/s^2], with
    ``u_sat = clip(u, +-v_max)`` (the amplifier cannot exceed its supply), ``u_ext`` an
    external push in volts-equivalent (the operator's hand) and Coulomb friction of
    magnitude ``coulomb`` opposing motion; at rest the joint sticks while
    ``|u_sat + u_ext| <= coulomb`` (static = Coulomb friction). The hard stops are
    inelastic: the joint stops dead at ``min_deg``/``max_deg`` and stays while pushed
    outward.

    Parameters
    ----------
    config : JointConfig
        The joint's parameters.
    angle_deg : float or None
        Initial angle [deg], within the limits; None starts at 0 deg clipped to the
        limits. The joint starts at rest.

    Attributes
    ----------
    config : JointConfig
        The joint's parameters.
    blocked : bool
        True jams the joint mechanically: it does not move whatever the input (used to
        test that the host detects a blocked joint).

    Raises
    ------
    ValueError
        If ``angle_deg`` is not finite or lies outside the limits.
    """

    def __init__(self, config: JointConfig, angle_deg: float | None = None) -> None:
        if angle_deg is None:
            angle_deg = min(max(0.0, config.min_deg), config.max_deg)
        if not config.min_deg <= angle_deg <= config.max_deg:
            raise ValueError(
                f"initial angle {angle_deg!r} deg outside the joint's limits "
                f"[{config.min_deg!r}, {config.max_deg!r}]"
            )
        self.config = config
        self.blocked = False
        self._angle = float(angle_deg)
        self._velocity = 0.0
        self._applied = 0.0
        # The loop steps at a fixed rate: cache the coefficients of the last step length.
        self._cached_dt = math.nan
        self._cached_coefficients = (1.0, 0.0, 0.0)

    @property
    def angle_deg(self) -> float:
        """True joint angle [deg]."""
        return self._angle

    @property
    def velocity_dps(self) -> float:
        """True joint velocity [deg/s]; exactly 0.0 while the joint sticks."""
        return self._velocity

    @property
    def applied_volts(self) -> float:
        """Voltage the amplifier applied in the last step, after clipping to +-v_max [V]."""
        return self._applied

    @property
    def encoder_counts(self) -> int:
        """Encoder reading [counts]: ``floor(angle/360 * counts_per_rev)``."""
        return math.floor(self._angle / 360.0 * self.config.counts_per_rev)

    @property
    def measured_deg(self) -> float:
        """Angle as the encoder reports it [deg]: within one count below the true angle."""
        return self.encoder_counts * 360.0 / self.config.counts_per_rev

    @property
    def at_limit(self) -> bool:
        """True while the joint rests on (or is pressed against) a hard stop."""
        return not self.config.min_deg < self._angle < self.config.max_deg

    def step(self, u_volts: float, dt: float, u_external: float = 0.0) -> None:
        """Advance the joint by ``dt`` seconds with its inputs held constant (zero-order hold).

        The linear dynamics are integrated exactly, so the result does not depend on how a
        time span is cut into steps; where the velocity reaches zero inside the step the
        crossing time is solved in closed form and the joint then sticks or reverses.
        Reaching a hard stop ends the motion for the rest of the step.

        Parameters
        ----------
        u_volts : float
            Drive output voltage [V]; clipped to +-v_max.
        dt : float
            Step length [s], > 0.
        u_external : float
            External push (the hand) in volts-equivalent [V]; not clipped.

        Raises
        ------
        ValueError
            If ``dt`` is not > 0 or an input is not finite.
        """
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be finite and > 0, got {dt!r}")
        if not (math.isfinite(u_volts) and math.isfinite(u_external)):
            raise ValueError(f"inputs must be finite, got u={u_volts!r}, u_external={u_external!r}")
        config = self.config
        u_sat = min(max(u_volts, -config.v_max), config.v_max)
        self._applied = u_sat
        if self.blocked:
            self._velocity = 0.0
            return
        if dt != self._cached_dt:
            self._cached_dt = dt
            self._cached_coefficients = _zoh_coefficients(config.a, dt)
        decay, g1, g2 = self._cached_coefficients

        u_net = u_sat + u_external
        angle, velocity, remaining = self._angle, self._velocity, dt
        # With constant input the velocity is monotone, so a step has at most two segments:
        # until the velocity reaches zero, then stuck or moving the other way.
        for _segment in range(2):
            if velocity == 0.0:
                if abs(u_net) <= config.coulomb:
                    break  # sticks for the rest of the step
                direction = math.copysign(1.0, u_net)
            else:
                direction = math.copysign(1.0, velocity)
            acceleration = config.K * (u_net - direction * config.coulomb)
            end_velocity = decay * velocity + g1 * acceleration
            if end_velocity * direction > 0.0:
                angle += g1 * velocity + g2 * acceleration
                velocity = end_velocity
                break
            # Friction (or the drive) brings the joint to rest within the step: solve
            # decay(t)*w0 + g1(t)*acc = 0 for t, i.e. t = ln(1 - a*w0/acc)/a (or -w0/acc).
            if config.a > 0:
                stop_time = math.log1p(-config.a * velocity / acceleration) / config.a
            else:
                stop_time = -velocity / acceleration
            stop_time = min(stop_time, remaining)
            _, stop_g1, stop_g2 = _zoh_coefficients(config.a, stop_time)
            angle += stop_g1 * velocity + stop_g2 * acceleration
            velocity = 0.0
            remaining -= stop_time
            if remaining <= 0.0 or self._outside_limits(angle):
                break
            decay, g1, g2 = _zoh_coefficients(config.a, remaining)
        # Velocity has one sign per segment, so the angle is monotone in it and checking
        # the end of the motion suffices to catch a stop being passed.
        if self._outside_limits(angle):
            angle = min(max(angle, config.min_deg), config.max_deg)
            velocity = 0.0
        self._angle, self._velocity = angle, velocity

    def _outside_limits(self, angle: float) -> bool:
        """Tell whether ``angle`` is beyond a hard stop."""
        return not self.config.min_deg <= angle <= self.config.max_deg
