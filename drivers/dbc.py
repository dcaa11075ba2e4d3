"""A DBC of the MIT-mode command and reply frames, for monitoring tools (SavvyCAN,
cantools, Vector, BUSMASTER, PlotJuggler's CAN plugin), built with cantools.

Each servo gets a command message (its id, 8 bytes: p, v, kp, kd, t) and a reply message
(its master id: the Damiao 8-byte layout with the state by name and the temperatures, or
the 6-byte MIT layout), the fields scaled by its model's ranges as the firmware maps them:
value = min + code * span / (2^bits - 1). One thing a DBC cannot say, said in every
message's comment: the firmware *truncates* a value to its code (``float_to_uint``), where
a DBC encoder rounds, so a frame a monitoring tool encodes may be one code off what the
host sends (the host's own encoder is ``drivers/mit_protocol.py``); and the special frames
(FF..FC enable, FD disable, FE set zero, FB clear error) are not commands.
"""

from __future__ import annotations

from dataclasses import dataclass

import cantools.database.can as dbc
from cantools.database.conversion import LinearConversion, NamedSignalConversion

from minihumanoid.drivers.mit_protocol import FRAME_BYTES, STATE_NAMES, reply_bytes
from minihumanoid.drivers.servo_models import ReplyLayout, ServoRanges

NOTE = (
    "MIT mode. The firmware truncates a value to its code (float_to_uint); a DBC encoder rounds, "
    "so a frame encoded from this DBC may be one code off the host's. FF FF FF FF FF FF FF FC/FD/FE/FB "
    "(enable, disable, set zero, clear error) are special frames, not commands."
)


@dataclass(frozen=True)
class DbcServo:
    """One servo of the DBC: a name for its messages, its ids, its model's ranges."""

    name: str
    servo_id: int
    master_id: int
    model: str
    ranges: ServoRanges


def _scaled(name: str, start: int, bits: int, lo: float, hi: float, unit: str) -> dbc.Signal:
    """A big-endian field (``start``: its most significant bit, DBC numbering) of ``bits``
    mapped onto [lo, hi] as the firmware's uint_to_float does."""
    scale = (hi - lo) / ((1 << bits) - 1)
    return dbc.Signal(
        name,
        start,
        bits,
        byte_order="big_endian",
        conversion=LinearConversion(scale=scale, offset=lo, is_float=False),
        minimum=lo,
        maximum=hi,
        unit=unit,
    )


def command_signals(r: ServoRanges) -> list[dbc.Signal]:
    """p (16 bits), v, kp, kd, t (12 bits each), MSB first (docs/can.md)."""
    return [
        _scaled("p_rad", 7, 16, -r.p_max_rad, r.p_max_rad, "rad"),
        _scaled("v_rad_s", 23, 12, -r.v_max_rad_s, r.v_max_rad_s, "rad/s"),
        _scaled("kp", 27, 12, 0.0, r.kp_max, "Nm/rad"),
        _scaled("kd", 47, 12, 0.0, r.kd_max, "Nm s/rad"),
        _scaled("t_ff_nm", 51, 12, -r.t_max_nm, r.t_max_nm, "Nm"),
    ]


def reply_signals(r: ServoRanges) -> list[dbc.Signal]:
    """The reply's fields in its model's layout."""
    values = [
        _scaled("p_rad", 15, 16, -r.p_max_rad, r.p_max_rad, "rad"),
        _scaled("v_rad_s", 31, 12, -r.v_max_rad_s, r.v_max_rad_s, "rad/s"),
        _scaled("t_nm", 35, 12, -r.t_max_nm, r.t_max_nm, "Nm"),
    ]
    if r.reply_layout == ReplyLayout.MIT_6:
        return [dbc.Signal("servo_id", 7, 8, byte_order="big_endian"), *values]
    states = NamedSignalConversion(scale=1, offset=0, choices=dict(STATE_NAMES), is_float=False)
    return [
        dbc.Signal("state", 7, 4, byte_order="big_endian", conversion=states),
        dbc.Signal("servo_id_nibble", 3, 4, byte_order="big_endian"),
        *values,
        dbc.Signal("t_mos_c", 55, 8, byte_order="big_endian", unit="degC"),
        dbc.Signal("t_rotor_c", 63, 8, byte_order="big_endian", unit="degC"),
    ]


def build_database(servos: list[DbcServo]) -> dbc.Database:
    """The command and reply messages of ``servos`` (ids must not repeat: a DBC names one
    message per id)."""
    messages, used = [], {}
    for s in servos:
        for frame_id, what in ((s.servo_id, "command"), (s.master_id, "reply")):
            if frame_id in used:
                raise ValueError(f"{s.name}: {what} id 0x{frame_id:X} is also {used[frame_id]}'s")
            used[frame_id] = f"{s.name} {what}"
        messages.append(
            dbc.Message(
                s.servo_id,
                f"{s.name}_cmd",
                FRAME_BYTES,
                command_signals(s.ranges),
                comment=f"{s.name}: command to servo 0x{s.servo_id:X} ({s.model}). {NOTE}",
                senders=["host"],
            )
        )
        messages.append(
            dbc.Message(
                s.master_id,
                f"{s.name}_reply",
                reply_bytes(s.ranges),
                reply_signals(s.ranges),
                comment=f"{s.name}: reply of servo 0x{s.servo_id:X} ({s.model}, {s.ranges.reply_layout}).",
                senders=[s.name],
            )
        )
    return dbc.Database(messages=messages, nodes=[dbc.Node("host"), *(dbc.Node(s.name) for s in servos)])
