"""candump -L lines (can-utils: ``(1700000000.123456) vcan0 110#0011223344556677 R``) to can.Message frames.

Why not python-can's CanutilsLogReader: it parses each data byte with its own
``int(..., 16)`` and reads only the bus-error class of an error frame as one
(any other class, e.g. ``20000100#`` "controller restarted", became a 29-bit
data frame with the class as its ID: 0x100, a DBC ID).  This reader builds the
same frames python-can does for every other line, about three times faster
(``bytearray.fromhex``), and every ID with CAN_ERR_FLAG an error frame:
``arbitration_id`` its error class, data and direction kept.  A line it cannot
read raises ValueError, as python-can's reader does, so hil.trace.reader
reports it the same way.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator

import can

__all__ = ["CAN_ERR_FLAG", "CAN_ERR_MASK", "candump_frames"]

CAN_ERR_FLAG = 0x20000000  # linux/can.h: this ID is an error frame ...
CAN_ERR_MASK = 0x1FFFFFFF  # ... and these bits of it are the error class (linux/can/error.h)
_CANFD_BRS, _CANFD_ESI = 0x01, 0x02  # linux/can.h: the flags digit after "##"


def candump_frames(lines: Iterable[str]) -> Iterator[can.Message]:
    """The frames of candump -L ``lines`` (blank lines skipped), one per line, in order."""
    message = can.Message
    for line in lines:
        fields = line.split()
        if not fields:
            continue
        if len(fields) == 4 and fields[3] in ("R", "T", "r", "t"):
            is_rx = fields[3] in ("R", "r")
        elif len(fields) == 3:
            is_rx = True
        else:
            raise ValueError(f"expected '(time) channel ID#data [R|T]', got {len(fields)} fields")
        stamp, channel, frame = fields[0], fields[1], fields[2]
        if stamp[:1] != "(" or stamp[-1:] != ")":
            raise ValueError(f"expected the time in parentheses, got {stamp[:30]!r}")
        can_id_text, data = frame.split("#", 1)
        can_id = int(can_id_text, 16)
        extended = len(can_id_text) > 3
        is_fd = brs = esi = False
        if data[:1] == "#":
            is_fd = True
            flags = int(data[1], 16)
            brs, esi = bool(flags & _CANFD_BRS), bool(flags & _CANFD_ESI)
            data = data[2:]
        remote = data[:1] in ("R", "r")
        if remote:
            payload, dlc = None, int(data[1:]) if len(data) > 1 else 0
        else:
            payload = _hex(data)
            dlc = len(payload)
        # positional (python-can < 5's order, as tests/test_traces.py checks field by field): 2.6x faster than
        # keywords, a second of a million-frame replay
        yield message(float(stamp[1:-1]), can_id & CAN_ERR_MASK, extended and not can_id & CAN_ERR_FLAG, remote,
                      bool(can_id & CAN_ERR_FLAG), int(channel) if channel.isdigit() else channel, dlc, payload,
                      is_fd, is_rx, brs, esi)


def _hex(text: str) -> bytearray:
    """Data bytes from hex digits (an odd last digit is a byte of its own, as python-can reads it)."""
    try:
        return bytearray.fromhex(text)
    except ValueError:
        return bytearray(int(text[i:i + 2], 16) for i in range(0, len(text), 2))
