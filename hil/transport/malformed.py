"""Errors a bus transport raises that the loops must tell apart from a failing bus.

python-can has one error type for a receive that went wrong
(``can.CanOperationError``), whether the interface is gone or one datagram was
garbage.  On SocketCAN the kernel hands over only well-formed frames; on an IP
transport (udp_multicast) anyone on the group can send bytes that are no CAN
frame.  Such a datagram is a malformed frame: counted and dropped, the next
frame read as usual - not a bus failure that latches a fault.
"""
from __future__ import annotations

import logging

import can

from hil.errors import HilError

__all__ = ["log_malformed", "MalformedFrame"]


class MalformedFrame(HilError, can.CanOperationError):
    """A received unit that is not a CAN frame (the message says what is wrong); the bus itself works."""


def log_malformed(log: logging.Logger, count: int, exc: MalformedFrame) -> None:
    """Say so for the first malformed frame and every 1000th after it (a flood must not flood the log)."""
    if count == 1 or count % 1000 == 0:
        log.warning("received a malformed frame (%d so far), dropped: %s", count, exc)
