"""The drive's parameter table: names and ids from the DBC, units, ranges and who may write."""

from __future__ import annotations

import math
from dataclasses import dataclass

from dbc import protocol
from dbc.protocol import ParamError, PowerState
from firmware_sim.plant import DriveJoint

#: States in which the safety limits and loop timing may not change: the joint may be moving.
_MOVING = frozenset({PowerState.ENABLED, PowerState.QUICK_STOP, PowerState.FAULT_REACTION})


@dataclass(frozen=True)
class ParameterSpec:
    """One entry of the parameter table.

    Attributes
    ----------
    name : str
        Name as in the DBC value table ``param_id``.
    unit : str
        Physical unit of the value.
    minimum, maximum : float
        Accepted range, inclusive.
    writable : bool
        False for read-only values.
    locked_in : frozenset of PowerState
        States in which a write is refused with WRONG_STATE.
    """

    name: str
    unit: str
    minimum: float
    maximum: float
    writable: bool = True
    locked_in: frozenset[PowerState] = frozenset()


def parameter_specs(joint: DriveJoint) -> dict[str, ParameterSpec]:
    """Return the parameter table of the drive of one joint, keyed by name.

    Parameters
    ----------
    joint : DriveJoint
        The joint the drive moves; its supply and hard limits bound the writable ranges.
    """
    lo, hi, supply = joint.min_deg, joint.max_deg, joint.v_max
    specs = [
        ParameterSpec("kp", "V/deg", 0.0, 1e4),
        ParameterSpec("ki", "V/(deg s)", 0.0, 1e6),
        ParameterSpec("kd", "V s/deg", 0.0, 1e3),
        ParameterSpec("setpoint_weight_p", "1", 0.0, 1.0),
        ParameterSpec("setpoint_weight_d", "1", 0.0, 1.0),
        ParameterSpec("derivative_filter", "s", 0.0, 1.0),
        ParameterSpec("voltage_limit", "V", 0.0, supply, locked_in=_MOVING),
        ParameterSpec("position_min", "deg", lo, hi, locked_in=_MOVING),
        ParameterSpec("position_max", "deg", lo, hi, locked_in=_MOVING),
        ParameterSpec("velocity_limit", "deg/s", 1.0, 650.0, locked_in=_MOVING),
        ParameterSpec("watchdog_timeout", "s", 0.01, 5.0),
        ParameterSpec("feedback_period", "s", 0.0005, 0.1),
        ParameterSpec("loop_rate", "Hz", 250.0, 20000.0, locked_in=_MOVING),
        ParameterSpec("stop_gain", "V s/deg", 0.01, 10.0),
        ParameterSpec("counts_per_rev", "1", 1.0, math.inf, writable=False),
        ParameterSpec("supply_voltage", "V", 0.0, math.inf, writable=False),
        ParameterSpec("hard_min", "deg", -math.inf, math.inf, writable=False),
        ParameterSpec("hard_max", "deg", -math.inf, math.inf, writable=False),
        ParameterSpec("rejected_frames", "1", 0.0, math.inf, writable=False),
    ]
    return {s.name: s for s in specs}


def default_values(joint: DriveJoint) -> dict[str, float]:
    """Return the values a drive holds at power-up (P-only gains of zero: it holds nothing).

    Timing defaults come from the DBC: the feedback period is the FEEDBACK cycle time and
    the watchdog timeout the ``WatchdogDefault`` attribute.
    """
    feedback = protocol.cycle_time("FEEDBACK", protocol.drive_nodes()[0])
    return {
        "kp": 0.0, "ki": 0.0, "kd": 0.0,
        "setpoint_weight_p": 1.0, "setpoint_weight_d": 0.0, "derivative_filter": 0.0,
        "voltage_limit": joint.v_max,
        "position_min": joint.min_deg, "position_max": joint.max_deg,
        "velocity_limit": 600.0,
        "watchdog_timeout": protocol.dbc_attribute("WatchdogDefault") / 1000.0,
        "feedback_period": feedback if feedback is not None else 0.002,
        "loop_rate": 1000.0,
        "stop_gain": 0.2,
        "counts_per_rev": float(joint.counts_per_rev),
        "supply_voltage": joint.v_max,
        "hard_min": joint.min_deg, "hard_max": joint.max_deg,
        "rejected_frames": 0.0,
    }


class ParameterTable:
    """The values of one drive's parameters, with the write rules of the firmware.

    Parameters
    ----------
    joint : DriveJoint
        The joint of this drive.
    """

    def __init__(self, joint: DriveJoint) -> None:
        self.specs = parameter_specs(joint)
        self.values = default_values(joint)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def write(self, name: str, value: float, state: PowerState) -> ParamError:
        """Write one value if the rules allow it; the table is unchanged otherwise.

        Returns
        -------
        ParamError
            OK, or why the write was refused.
        """
        spec = self.specs.get(name)
        if spec is None:
            return ParamError.UNKNOWN_PARAMETER
        if not spec.writable:
            return ParamError.READ_ONLY
        if state in spec.locked_in:
            return ParamError.WRONG_STATE
        if not spec.minimum <= value <= spec.maximum or not self._consistent(name, value):
            return ParamError.OUT_OF_RANGE
        self.values[name] = value
        return ParamError.OK

    def _consistent(self, name: str, value: float) -> bool:
        # The soft position window must stay a window.
        if name == "position_min":
            return value < self.values["position_max"]
        if name == "position_max":
            return value > self.values["position_min"]
        return True
