"""Own frames dropped in the kernel on python-can ``udp_multicast`` buses (which this
project opens only inside a private network namespace with nothing but loopback, DESIGN §12).

A process on a ``udp_multicast`` bus receives every frame it sends (multicast loopback must
stay on: it is how the other processes on the machine hear it). The daemon would take 18
of its own commands back each cycle and the simulated robot its own 21 replies and IMU
frames, each costing python-can ~20 µs to receive and unpack (``docs/can.md``) before our
code ignores it. A classic BPF socket filter on the bus's socket drops them before they
are queued, so python-can never sees them: the earliest place there is.

The filter reads the arbitration id where python-can's own encoder (``pack_message``, a
msgpack map) puts it, found by packing probe frames with that encoder, so a python-can
that changes its layout only makes the filter keep everything (the frames are then
ignored in Python, as before). Only frames whose id this process itself sends are
dropped; on a bus that echoes, those are frames no reader here wants.
"""

from __future__ import annotations

import ctypes
import socket
import struct
from collections.abc import Iterable

import can

SO_ATTACH_FILTER = 26  # <asm-generic/socket.h>
UDP_HEADER_BYTES = 8  # a UDP socket's filter sees the datagram from its UDP header on
_LD_B, _LD_H, _JEQ, _JGE, _JA, _RET = 0x30, 0x28, 0x15, 0x35, 0x05, 0x06
KEEP, DROP = 0xFFFFFFFF, 0
MAX_IDS = 200  # the filter's jumps are 8-bit


def _id_layout() -> tuple[int, int, int] | None:
    """(offset of the id's msgpack marker, the first byte of a packed frame, the byte 15
    before the marker: the "arbitration_id" key's str marker), or None when python-can's
    encoder does not pack ids as this filter reads them."""
    try:
        from can.interfaces.udp_multicast.utils import pack_message
    except ImportError:  # no msgpack: no udp_multicast either
        return None

    def packed(can_id: int) -> bytes:
        return pack_message(can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes(8)))

    wide = packed(0x1AB)
    offset = wide.find(b"\xcd\x01\xab")
    if offset < 15 or wide[offset - 15] != 0xAE:
        return None
    narrow, byte = packed(0x05), packed(0xC8)
    if narrow[offset] != 0x05 or byte[offset : offset + 2] != b"\xcc\xc8":
        return None
    if narrow[:offset] != wide[:offset]:
        return None
    return offset, wide[0], wide[offset - 15]


def echo_filter_program(ids: Iterable[int]) -> bytes | None:
    """The BPF program (``struct sock_filter[]``) that drops python-can udp_multicast
    datagrams carrying one of ``ids``; None when python-can's layout is not the expected."""
    layout = _id_layout()
    ids = sorted(set(ids))
    if layout is None or not ids or len(ids) > MAX_IDS:
        return None
    marker, first, key_marker = layout
    offset = UDP_HEADER_BYTES + marker
    # (label, code, jump if true, jump if false, k); jumps name labels, resolved below
    steps: list[tuple[str | None, int, int | str, int | str, int | str]] = [
        (None, _LD_B, 0, 0, UDP_HEADER_BYTES),
        (None, _JEQ, 0, "keep", first),
        (None, _LD_B, 0, 0, offset - 15),
        (None, _JEQ, 0, "keep", key_marker),
        (None, _LD_B, 0, 0, offset),
        (None, _JGE, 0, "compare", 0x80),  # a positive fixint is the id itself
        (None, _JEQ, 0, "uint16", 0xCC),
        (None, _LD_B, 0, 0, offset + 1),
        (None, _JA, 0, 0, "compare"),
        ("uint16", _JEQ, 0, "keep", 0xCD),
        (None, _LD_H, 0, 0, offset + 1),
        ("compare", _JEQ, "drop", 0, ids[0]),
        *[(None, _JEQ, "drop", 0, can_id) for can_id in ids[1:]],
        ("keep", _RET, 0, 0, KEEP),
        ("drop", _RET, 0, 0, DROP),
    ]
    where = {label: k for k, (label, *_) in enumerate(steps) if label is not None}

    def jump(k: int, target: int | str) -> int:
        return where[target] - k - 1 if isinstance(target, str) else target

    out = bytearray()
    for k, (_, code, jt, jf, value) in enumerate(steps):
        out += struct.pack("HBBI", code, jump(k, jt), jump(k, jf), jump(k, value) if code == _JA else value)
    return bytes(out)


def udp_multicast_socket(bus: can.BusABC) -> socket.socket | None:
    """The socket behind a python-can ``udp_multicast`` bus, None for any other bus."""
    try:
        from can.interfaces.udp_multicast import UdpMulticastBus
    except ImportError:
        return None
    if not isinstance(bus, UdpMulticastBus):
        return None
    inner = getattr(bus, "_multicast", None)
    sock = getattr(inner, "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def drop_own_frames(bus: can.BusABC, ids: Iterable[int]) -> bool:
    """On a ``udp_multicast`` bus, drop received frames with one of ``ids`` (the ids this
    process sends) in the kernel. Returns whether a filter was attached (False for other
    interfaces, where the frames are not echoed or are ignored in Python)."""
    sock = udp_multicast_socket(bus)
    if sock is None:
        return False
    program = echo_filter_program(ids)
    if program is None:
        return False
    buffer = ctypes.create_string_buffer(program, len(program))
    fprog = struct.pack("HL", len(program) // 8, ctypes.addressof(buffer))
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
    except OSError:
        return False
    return True
