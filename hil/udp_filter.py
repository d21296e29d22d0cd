"""A kernel receive filter for python-can's udp_multicast bus: the analogue of SocketCAN's CAN_RAW_FILTER.

udp_multicast loops every datagram back to every member socket, the sender's
own included, and python-can filters by ID only after it has received the
datagram, unpacked it (msgpack) and built a ``can.Message`` - 15-35 us a frame
on this machine.  Per 1 ms period the emulator received three datagrams of
which two were its own sensor frames, the daemon three of which one was its
own command.  A classic BPF socket filter (``SO_ATTACH_FILTER``) drops them in
the kernel instead: it reads the arbitration ID and the extended flag at their
fixed places in python-can's msgpack layout (:func:`can.interfaces.udp_multicast.utils.pack_message`:
a map whose first keys are ``timestamp`` (always a float64) and
``arbitration_id``, then ``is_extended_id``) and accepts only the wanted
(ID, extended) pairs.

It is a pre-filter only: python-can's own filters stay installed, so a frame
the program lets through by mistake is still dropped in Python.  It fails open:
a datagram whose layout it does not recognise is accepted, and if python-can's
layout ever changes (checked against ``pack_message`` when attaching) no filter
is attached at all.
"""
from __future__ import annotations

import ctypes
import logging
import socket
import struct
from collections.abc import Iterable

import can

log = logging.getLogger("hil.bus")

SO_ATTACH_FILTER = 26  # linux/asm-generic/socket.h
_UDP_HEADER = 8        # a UDP socket filter sees the datagram from its UDP header on
_ID_AT = 35            # offset of the arbitration ID's msgpack type byte in the payload

# classic BPF opcodes (linux/filter.h)
_LD_W, _LD_H, _LD_B = 0x20, 0x28, 0x30         # BPF_LD | BPF_{W,H,B} | BPF_ABS
_TAX, _TXA = 0x07, 0x87                        # X = A; A = X (the ID waits in X while A checks the flag)
_JEQ, _JGE, _JA = 0x15, 0x35, 0x05             # BPF_JMP | BPF_{JEQ,JGE,JA} | BPF_K
_RET = 0x06                                    # BPF_RET | BPF_K
_ACCEPT, _DROP = 0xFFFFFFFF, 0

# msgpack: how the ID is encoded -> (type byte or None for a positive fixint, load opcode, ID offset, ID width
# in bytes, offset of the is_extended_id value); the key "is_extended_id" takes 15 bytes after the ID.
_ENCODINGS = ((None, _LD_B, 35, 1, 51), (0xCC, _LD_B, 36, 1, 52), (0xCD, _LD_H, 36, 2, 53), (0xCE, _LD_W, 36, 4, 55))
_FALSE, _TRUE = 0xC2, 0xC3


class _Program:
    """A tiny cBPF assembler: instructions with symbolic forward jump targets."""

    def __init__(self) -> None:
        self.code: list[tuple[int, str | int, str | int, int]] = []
        self.labels: dict[str, int] = {}

    def op(self, code: int, k: int = 0, jt: str | int = 0, jf: str | int = 0) -> None:
        self.code.append((code, jt, jf, k))

    def label(self, name: str) -> None:
        self.labels[name] = len(self.code)

    def assemble(self) -> bytes:
        out = bytearray()
        for i, (code, jt, jf, k) in enumerate(self.code):
            rel = [self.labels[j] - i - 1 if isinstance(j, str) else j for j in (jt, jf)]
            if code == _JA and isinstance(jt, str):      # unconditional: the target goes in k
                k, rel = self.labels[jt] - i - 1, [0, 0]
            if not all(0 <= r <= 255 for r in rel):
                raise ValueError("BPF jump out of range")
            out += struct.pack("HBBI", code, rel[0], rel[1], k)
        return bytes(out)


def filter_program(receive: Iterable[tuple[int, bool]], base: int = _UDP_HEADER) -> bytes:
    """The cBPF instructions (struct sock_filter[]) accepting exactly the (ID, extended) pairs of ``receive``."""
    wanted = {False: sorted({i for i, ext in receive if not ext}), True: sorted({i for i, ext in receive if ext})}
    p = _Program()
    p.op(_LD_B, base + _ID_AT)
    for n, (type_byte, load, id_at, _, flag_at) in enumerate(_ENCODINGS):
        nxt = f"enc{n + 1}"
        if type_byte is None:
            p.op(_JGE, 0x80, nxt, 0)                     # < 0x80: a positive fixint is the ID itself
        else:
            p.op(_JEQ, type_byte, 0, nxt)
            p.op(load, base + id_at)
        p.op(_TAX)
        p.op(_LD_B, base + flag_at)
        p.op(_JA, 0, "flag")
        p.label(nxt)                                     # A still holds the type byte
    p.op(_RET, _ACCEPT)                                  # an ID encoding we do not know: fail open
    p.label("flag")
    p.op(_JEQ, _FALSE, "std", 0)
    p.op(_JEQ, _TRUE, "ext", 0)
    p.op(_RET, _ACCEPT)                                  # not a bool: fail open
    for kind, ids in (("std", wanted[False]), ("ext", wanted[True])):
        p.label(kind)
        p.op(_TXA)
        for frame_id in ids:
            p.op(_JEQ, frame_id, "accept", 0)
        p.op(_RET, _DROP)
    p.label("accept")
    p.op(_RET, _ACCEPT)
    return p.assemble()


def layout_matches() -> bool:
    """Whether python-can still packs frames the way :func:`filter_program` reads them."""
    from can.interfaces.udp_multicast.utils import pack_message
    for frame_id, ext in ((0x5A, False), (0xA5, False), (0x7A5, False), (0x1ABCDEF, True)):
        data = pack_message(can.Message(arbitration_id=frame_id, is_extended_id=ext, data=bytes(8)))
        for type_byte, _, id_at, width, flag_at in _ENCODINGS:
            if (type_byte is None and data[_ID_AT] < 0x80) or data[_ID_AT] == type_byte:
                break
        else:
            return False
        if int.from_bytes(data[id_at:id_at + width], "big") != frame_id or data[flag_at] != (_TRUE if ext else _FALSE):
            return False
    return True


def attach(bus: can.BusABC, receive: Iterable[tuple[int, bool]]) -> bool:
    """Attach the filter for ``receive`` to a udp_multicast bus's socket; False (logged) when it cannot."""
    receive = list(receive)
    if not receive:
        return False            # python-can: no filters = every frame
    try:
        if not layout_matches():
            log.warning("udp_multicast: python-can's datagram layout is not the one expected; "
                        "no kernel receive filter (python-can still filters by ID)")
            return False
        code = filter_program(receive)
        buf = ctypes.create_string_buffer(code, len(code))
        fprog = struct.pack("HL", len(code) // 8, ctypes.addressof(buf))
        sock = socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_DGRAM)  # a dup of the bus's socket
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, fprog)
        finally:
            sock.close()
    except (OSError, ValueError, AttributeError) as exc:
        log.warning("udp_multicast: no kernel receive filter (%s); python-can still filters by ID", exc)
        return False
    log.debug("udp_multicast: kernel receive filter for %d IDs attached", len(receive))
    return True
