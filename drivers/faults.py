"""Why the robot was taken to its safe state: one code per kind of fault, from every layer
that detects one — the buses (here), the controller's divergence check, the runtime's fall
and overrun checks. It lives in ``drivers/``, the lowest layer, so that every other layer
can name its faults with it.

A ``Fault`` is its message (a ``str``: what a log line, an event or a test's reader sees)
carrying its ``code`` (what a program decides on: a test asserts the code, not the wording).
"""

from __future__ import annotations

from enum import StrEnum


class FaultCode(StrEnum):
    SERVO_SILENT = "servo_silent"  # no reply to N commands actually sent over T ms
    SERVO_ERROR = "servo_error"  # the servo reports an error state code
    SERVO_DISABLED = "servo_disabled"  # a servo reports itself disabled while enabled
    IMU_SILENT = "imu_silent"  # no IMU sample for N cycles over T ms
    IMU_SENSOR_ERROR = "imu_sensor_error"  # the IMU flags its own sample as bad
    BUS_STALL = "bus_stall"  # every servo of a bus silent at once for stall_fault_ms
    BUS_FLOOD = "bus_flood"  # malformed frames beyond the flood limit, cycles running
    MODEL_DIVERGED = "model_diverged"  # the COM-ZMP model ran away from the robot (or is not finite)
    IK_NON_FINITE = "ik_non_finite"  # the IK's joint reference is not finite: the last command held
    FALL = "fall"  # the torso tilts beyond the limit (the IMU; ground truth in a simulation)
    OVERRUN = "overrun"  # consecutive overruns of the loop's period
    NON_FINITE_TARGET = "non_finite_target"  # a command that could not be sent: nothing was
    CONFIGURE_TIMEOUT = "configure_timeout"  # servos that never answered before enable
    BUS_UNAVAILABLE = "bus_unavailable"  # a bus that would not open, or another process owns it
    STOPPED_BEFORE_ENABLE = "stopped_before_enable"  # a signal or stop command during configure
    INTERNAL_ERROR = "internal_error"  # an unexpected exception: a bug, still ended safely


class Fault(str):
    """A fault's message, with its ``code``."""

    code: FaultCode

    def __new__(cls, code: FaultCode, message: str) -> Fault:
        fault = super().__new__(cls, message)
        fault.code = FaultCode(code)
        return fault

    def __repr__(self) -> str:
        return f"Fault({self.code.name}, {str.__repr__(self)})"
