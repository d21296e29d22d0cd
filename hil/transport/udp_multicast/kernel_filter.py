"""A kernel receive filter for the udp_multicast datagram: the analogue of SocketCAN's CAN_RAW_FILTER.

udp_multicast loops every datagram back to every member socket, the sender's
own included, and python-can filters by ID only after it has received the
datagram, unpacked it and built a ``can.Message``.  Per 1 ms period the
emulator received three datagrams of which two were its own sensor frames, the
daemon three of which one was its own command.  A classic BPF socket filter
(``SO_ATTACH_FILTER``) drops them in the kernel instead: it reads the
arbitration ID and the extended flag at their fixed places in python-can's
msgpack layout (:mod:`hil.transport.udp_multicast.wire`: a map whose first keys are ``timestamp``,
always a float64, ``arbitration_id``, then ``is_extended_id``) and accepts only
the wanted (ID, extended) pairs.  :class:`hil.transport.udp_multicast.bus.UdpMulticastBus` attaches
it from python-can's ``_apply_filters`` hook.

The program fails open: a datagram that does not start like python-can's
(shorter than the ID and flag, another first key, an ID encoding or flag it
does not know) is accepted, so the receiver sees it and rejects or filters it
itself.  For a datagram in the layout it reads the ID and flag exactly, so the
receiver need not filter those again (:func:`exact_pairs` says for which
python-can filter lists that holds).
"""
from __future__ import annotations

import ctypes
import errno
import socket
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from hil.transport.udp_multicast import wire as udp_wire

__all__ = ["EXTENDED_MASK", "SO_ATTACH_FILTER", "SO_DETACH_FILTER", "STANDARD_MASK", "attach", "detach",
           "exact_pairs", "filter_program"]

SO_ATTACH_FILTER, SO_DETACH_FILTER = 26, 27  # linux/asm-generic/socket.h
STANDARD_MASK, EXTENDED_MASK = 0x7FF, 0x1FFF_FFFF
_UDP_HEADER = 8        # a UDP socket filter sees the datagram from its UDP header on

# classic BPF opcodes (linux/filter.h)
_LD_W, _LD_H, _LD_B, _LD_LEN = 0x20, 0x28, 0x30, 0x80  # BPF_LD | BPF_{W,H,B} | BPF_ABS; BPF_LD | BPF_W | BPF_LEN
_TAX, _TXA = 0x07, 0x87                        # X = A; A = X (the ID waits in X while A checks the flag)
_JEQ, _JGE, _JA = 0x15, 0x35, 0x05             # BPF_JMP | BPF_{JEQ,JGE,JA} | BPF_K
_RET = 0x06                                    # BPF_RET | BPF_K
_ACCEPT, _DROP = 0xFFFF_FFFF, 0
_LOAD = {1: _LD_B, 2: _LD_H, 4: _LD_W}
_FALSE, _TRUE = udp_wire.FLAG_STD[-1], udp_wire.FLAG_EXT[-1]


def _encodings() -> list[tuple[int | None, int, int, int]]:
    """Per msgpack ID encoding (udp_wire.ENCODINGS): (type byte or None for a positive fixint, load opcode,
    offset of the ID value, offset of the is_extended_id value), offsets in the datagram."""
    out = []
    for type_byte, code, _, _ in udp_wire.ENCODINGS:
        width = struct.calcsize(code)
        id_at = udp_wire.ID_AT + (type_byte is not None)
        out.append((type_byte, _LOAD[width], id_at, id_at + width + len(udp_wire.FLAG_STD) - 1))
    return out


_ENCODINGS = _encodings()
_MIN_LEN = max(flag_at for *_, flag_at in _ENCODINGS) + 1   # the last byte the program reads, plus one


def _prefix_words() -> list[tuple[int, int]]:
    """(offset, big-endian 32-bit value) covering the fixed bytes before the ID: the map header and the
    "timestamp" key with its float64 type byte, then the "arbitration_id" key (the last word may overlap)."""
    words = []
    for at, fixed in ((0, udp_wire.HEAD), (len(udp_wire.HEAD) + 8, udp_wire.KEY_ID)):
        for off in sorted({*range(0, len(fixed) - 3, 4), len(fixed) - 4}):
            words.append((at + off, int.from_bytes(fixed[off:off + 4], "big")))
    return words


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
    """The cBPF instructions (struct sock_filter[]) accepting exactly the (ID, extended) pairs of ``receive``
    among the datagrams in python-can's layout, and every datagram not in it."""
    receive = list(receive)
    wanted = {False: sorted({i for i, ext in receive if not ext}), True: sorted({i for i, ext in receive if ext})}
    p = _Program()
    p.op(_LD_LEN)
    p.op(_JGE, base + _MIN_LEN, 0, "open")               # too short to read: not ours to judge
    for at, word in _prefix_words():
        p.op(_LD_W, base + at)
        p.op(_JEQ, word, 0, "open")                      # another first key or timestamp type: fail open
    p.op(_LD_B, base + udp_wire.ID_AT)
    for n, (type_byte, load, id_at, flag_at) in enumerate(_ENCODINGS):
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
    p.label("open")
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


def exact_pairs(filters: Sequence[Mapping[str, Any]]) -> list[tuple[int, bool]] | None:
    """The (ID, extended) pairs that python-can's ``filters`` match among valid frames, or None where a
    filter lets a range of IDs through (a mask narrower than the ID, no ``extended`` key): the program
    matches whole IDs only."""
    pairs = []
    for f in filters:
        ext, can_id, mask = f.get("extended"), f.get("can_id"), f.get("can_mask")
        if ext not in (True, False) or type(can_id) is not int or type(mask) is not int:
            return None
        width = EXTENDED_MASK if ext else STANDARD_MASK
        if mask & width != width:
            return None
        if not can_id & mask & ~width:                   # else: bits above the ID width, no valid frame matches
            pairs.append((can_id & width, bool(ext)))
    return pairs


def attach(sock: socket.socket, receive: Iterable[tuple[int, bool]]) -> None:
    """Attach (or replace) the filter for the pairs of ``receive`` on a udp_multicast socket.

    :raises OSError: the kernel refused it
    :raises ValueError: too many IDs for the program's jumps, or python-can's layout is not the expected one
    """
    if not udp_wire.CANONICAL:
        raise ValueError("python-can's datagram layout is not the one the program reads")
    code = filter_program(receive)
    buf = ctypes.create_string_buffer(code, len(code))
    sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER, struct.pack("HL", len(code) // 8, ctypes.addressof(buf)))


def detach(sock: socket.socket) -> None:
    """Remove the socket's filter, if any (then the socket receives every datagram again)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
    except OSError as exc:
        if exc.errno != errno.ENOENT:                    # ENOENT: none attached
            raise
