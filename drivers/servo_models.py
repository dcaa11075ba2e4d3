"""Actuator models: the ranges an MIT-mode servo maps its 16/12-bit fields onto, and the
layout of its reply.

The host and the servo must agree on these exactly (they are the ``P_MAX``, ``V_MAX``,
``T_MAX`` registers of a Damiao servo, the ``#define``s of a Mini Cheetah build), or every
command is silently scaled wrong. Positions, velocities and torques are symmetric around
zero; kp and kd run from zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum


class ReplyLayout(StrEnum):
    """How a servo answers (docs/can.md). Both carry p (16 bits), v (12) and torque or
    current (12) in bytes 1-5, as the reference firmware packs them."""

    DAMIAO_8 = "damiao-8"  # 8 bytes: state<<4 | id nibble, p, v, t, T_mos, T_rotor
    MIT_6 = "mit-6"  # 6 bytes, the original mini-cheetah firmware: the full id, p, v, t


@dataclass(frozen=True)
class ServoRanges:
    """Ranges of one actuator model (all > 0, finite)."""

    p_max_rad: float  # position over [-p_max, +p_max]
    v_max_rad_s: float  # velocity over [-v_max, +v_max]
    t_max_nm: float  # torque over [-t_max, +t_max]
    kp_max: float = 500.0  # kp (Nm/rad) over [0, kp_max]
    kd_max: float = 5.0  # kd (Nm s/rad) over [0, kd_max]
    reply_layout: ReplyLayout = ReplyLayout.DAMIAO_8

    def __post_init__(self) -> None:
        for name in ("p_max_rad", "v_max_rad_s", "t_max_nm", "kp_max", "kd_max"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


# Published defaults. A servo can be reconfigured; what counts is what its registers hold.
SERVO_MODELS: dict[str, ServoRanges] = {
    # Damiao DM-J series, MIT mode: the PMAX/VMAX/TMAX defaults of the vendor's host code,
    # cmjang/DM_Control_Python DM_CAN.py (`DM_4310_Limit = Limit_Motor(12.5, 30, 10)`,
    # 4310_48V (12.5, 50, 10), 4340 (12.5, 10, 28), 8009 (12.5, 45, 54); kp 0..500, kd 0..5
    # in its float_to_uint calls). Some copies of DM_CAN.py list the 4340 with V 8: a servo's
    # VMAX register is what counts.
    "damiao-4310": ServoRanges(12.5, 30.0, 10.0, 500.0, 5.0),
    "damiao-4310-48v": ServoRanges(12.5, 50.0, 10.0, 500.0, 5.0),
    "damiao-4340": ServoRanges(12.5, 10.0, 28.0, 500.0, 5.0),
    "damiao-8009": ServoRanges(12.5, 45.0, 54.0, 500.0, 5.0),
    # Mini Cheetah motor controller (Ben Katz's firmware, the original MIT-mode protocol):
    # P +-12.5, V +-65, T +-18, KP 0..500, KD 0..5, the limits its host code #defines
    # (e.g. ShiWarai/RobotDogAlpha src/motor_controller/limits.hpp). Newer builds of
    # bgkatz/motorcontrol keep them in flash (P_MAX, V_MAX, KP_MAX, KD_MAX registers). Its
    # reply is the classic 6 bytes (pack_reply: the controller's id, p, v, current as torque;
    # no state, no temperatures).
    "mini-cheetah": ServoRanges(12.5, 65.0, 18.0, 500.0, 5.0, ReplyLayout.MIT_6),
    # CubeMars AK, pre-V3 MIT firmware: `MIT_Params` of neurobionics/TMotorCANControl
    # src/TMotorCANControl/mit_can.py (thresholds from the cubemars.com datasheets). V3
    # firmware changed some ranges (e.g. P +-12.56): check the servo's own settings.
    "cubemars-ak80-6": ServoRanges(12.5, 76.0, 12.0, 500.0, 5.0),
    "cubemars-ak80-9": ServoRanges(12.5, 50.0, 18.0, 500.0, 5.0),
    "cubemars-ak70-10": ServoRanges(12.5, 50.0, 25.0, 500.0, 5.0),
    "cubemars-ak10-9": ServoRanges(12.5, 50.0, 65.0, 500.0, 5.0),
}

DEFAULT_SERVO_MODEL = "damiao-4310"


def servo_model(name: str) -> ServoRanges:
    """The ranges of a known actuator model; ValueError naming it and the known ones."""
    try:
        return SERVO_MODELS[name]
    except KeyError:
        known = ", ".join(sorted(SERVO_MODELS))
        raise ValueError(f"unknown servo model {name!r}; known: {known}") from None
