"""python-can's udp_multicast datagram, packed and unpacked without msgpack for classic data frames.

The wire format is python-can's own (:func:`can.interfaces.udp_multicast.utils.pack_message`):
a msgpack map of the eleven ``can.Message`` fields, always in the same order.
For the frames a controller bus carries (a classic data frame: not remote, not
an error frame, not FD, no channel, a float timestamp, up to 8 data bytes)
every byte of that map but the timestamp, the ID and the data is fixed, so a
precompiled ``struct.Struct`` per (ID encoding, data length) packs and unpacks
it in one C call: 1.0 us to pack instead of 3.0, 2.5 us to unpack into a
``can.Message`` instead of 6.4 on this machine (msgpack spends most of its time
making the eleven key strings and the dict).

The fast paths are exact, not approximate:

* :func:`pack` returns ``pack_message(msg)`` byte for byte for every message
  (other messages go to ``pack_message`` itself);
* :func:`unpack_canonical` accepts a datagram only if it has the layout
  ``pack_message`` gives a valid classic data frame (every fixed byte
  compared, the ID within its 11/29 bits, DLC = data length <= 8) and then
  builds the same ``can.Message`` as python-can's receiver (kernel timestamp,
  ``is_rx``), with no ``Message._check`` left to do;
* anything else goes to :func:`unpack_any`: msgpack and ``can.Message(check=True)``
  as python-can does, stricter in one point: the map must hold exactly the
  eleven keys (python-can fills missing ones with defaults - a datagram
  without ``is_extended_id`` would become an extended frame).

:func:`layout_matches` checks the installed python-can against this table;
where it does not match, ``pack``/``unpack_canonical`` fall back to
python-can's own functions (see the end of this module).
"""
from __future__ import annotations

import logging
import struct
from collections.abc import Callable

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message

from hil.transport.malformed import MalformedFrame

__all__ = ["CANONICAL", "ENCODINGS", "FLAG_EXT", "FLAG_STD", "HEAD", "ID_AT", "KEY_DATA", "KEY_ID", "KEYS",
           "MAX_DATA", "MIDDLE", "TAIL", "layout_matches", "unpack_any"]

log = logging.getLogger(__name__)

# the fixed bytes of pack_message's map for a classic data frame (msgpack: 0x8b map of 11, 0xa0|n fixstr,
# 0xcb float64, 0xc2/0xc3 false/true, 0xc0 nil, 0xc4 bin8)
HEAD = b"\x8b\xa9timestamp\xcb"                       # then the sender's timestamp, 8 bytes
KEY_ID = b"\xaearbitration_id"                        # then the ID in its msgpack encoding
FLAG_STD, FLAG_EXT = b"\xaeis_extended_id\xc2", b"\xaeis_extended_id\xc3"
MIDDLE = b"\xafis_remote_frame\xc2\xaeis_error_frame\xc2\xa7channel\xc0\xa3dlc"  # then the DLC (fixint)
KEY_DATA = b"\xa4data\xc4"                            # then the data length and the data
TAIL = b"\xa5is_fd\xc2\xaebitrate_switch\xc2\xb5error_state_indicator\xc2"
ID_AT = len(HEAD) + 8 + len(KEY_ID)                   # offset of the ID's first byte (35)
MAX_DATA = 8
KEYS = frozenset(("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
                  "channel", "dlc", "data", "is_fd", "bitrate_switch", "error_state_indicator"))

#: msgpack's encodings of a non-negative ID: (type byte or None for a positive fixint, struct code of the
#: value, first ID it is used for, first ID it is not); the is_extended_id flag follows the value.
ENCODINGS = ((None, "B", 0, 0x80), (0xCC, "B", 0x80, 0x100), (0xCD, "H", 0x100, 0x10000),
             (0xCE, "I", 0x10000, 0x1_0000_0000))

_Fields = tuple  # (HEAD, KEY_ID[+type byte], ID, flag, MIDDLE, dlc, KEY_DATA, length, data, TAIL)


def _struct(type_byte: int | None, code: str, n_data: int) -> struct.Struct:
    """The datagram of one ID encoding and data length as one Struct (the sender's timestamp included)."""
    key = len(KEY_ID) + (type_byte is not None)
    return struct.Struct(f">{len(HEAD)}sd{key}s{code}{len(FLAG_STD)}s{len(MIDDLE)}sB{len(KEY_DATA)}sB{n_data}s"
                         f"{len(TAIL)}s")


def _tables() -> tuple[list[tuple[int, bytes, list[Callable[..., bytes]]]],
                       dict[int, tuple[Callable[[bytes], _Fields], bytes]]]:
    """Encoders by ID range; decoders by ``len(datagram) << 8 | datagram[ID_AT]`` (the ID's first byte)."""
    encoders, decoders = [], {}
    for type_byte, code, first, end in ENCODINGS:
        key = KEY_ID if type_byte is None else KEY_ID + bytes((type_byte,))
        structs = [_struct(type_byte, code, n) for n in range(MAX_DATA + 1)]
        encoders.append((end, key, [s.pack for s in structs]))
        for s in structs:
            for first_byte in (range(first, end) if type_byte is None else (type_byte,)):
                decoders[s.size << 8 | first_byte] = (s.unpack, key)
    return encoders, decoders


_ENCODERS, _DECODERS = _tables()


def _pack_lean(msg: can.Message) -> bytes:
    """``pack_message(msg)``, byte for byte; a Struct for classic data frames, python-can's function for the rest."""
    data = msg.data
    n = len(data)
    arb = msg.arbitration_id
    ts = msg.timestamp
    ext = msg.is_extended_id
    if (n <= MAX_DATA and type(data) is bytearray and msg.dlc == n and type(msg.dlc) is int
            and type(ts) is float and type(arb) is int and arb >= 0 and msg.channel is None
            and (ext is True or ext is False)
            and msg.is_remote_frame is msg.is_error_frame is msg.is_fd is msg.bitrate_switch
            is msg.error_state_indicator is False):
        for end, key, packers in _ENCODERS:
            if arb < end:
                return packers[n](HEAD, ts, key, arb, FLAG_EXT if ext else FLAG_STD, MIDDLE, n, KEY_DATA, n,
                                  data, TAIL)
    return pack_message(msg)


def _unpack_lean(datagram: bytes, timestamp: float) -> can.Message | None:
    """The frame of a datagram in ``pack_message``'s layout of a valid classic data frame; None for any other."""
    try:
        unpack, key = _DECODERS[len(datagram) << 8 | datagram[ID_AT]]
    except (KeyError, IndexError):
        return None
    head, _, key_id, arb, flag, middle, dlc, key_data, length, data, tail = unpack(datagram)
    if flag == FLAG_STD:
        ext, id_end = False, 0x800
    elif flag == FLAG_EXT:
        ext, id_end = True, 0x2000_0000
    else:
        return None
    if (arb >= id_end or dlc != length or length != len(data) or head != HEAD or key_id != key
            or middle != MIDDLE or key_data != KEY_DATA or tail != TAIL):
        return None
    return can.Message(timestamp, arb, ext, False, False, None, dlc, data, False, True, False, False)


def unpack_any(datagram: bytes, timestamp: float) -> can.Message:
    """python-can's decode (msgpack, ``Message(check=True)``) with the eleven keys required.

    :raises MalformedFrame: (a ``can.CanOperationError``) naming what is wrong with the datagram
    """
    try:
        fields = msgpack.unpackb(datagram, raw=False)
    except Exception as exc:  # msgpack raises ValueError subclasses, TypeError, and more on garbage
        raise MalformedFrame(f"could not unpack a received datagram of {len(datagram)} bytes: "
                             f"not msgpack ({type(exc).__name__}: {exc})") from exc
    if type(fields) is not dict:
        raise MalformedFrame(f"could not unpack a received datagram of {len(datagram)} bytes: expected a "
                             f"map (python-can's pack_message), got {type(fields).__name__}")
    if fields.keys() != KEYS:
        raise MalformedFrame(f"could not unpack a received datagram of {len(datagram)} bytes: keys missing "
                             f"{sorted(KEYS - fields.keys())}, unknown keys {sorted(fields.keys() - KEYS)} "
                             f"(python-can's pack_message sends exactly {sorted(KEYS)})")
    fields["timestamp"] = timestamp
    try:
        return can.Message(check=True, **fields)
    except (TypeError, ValueError) as exc:
        raise MalformedFrame(f"could not unpack a received datagram of {len(datagram)} bytes: "
                             f"not a valid CAN frame ({exc})") from exc


def layout_matches() -> bool:
    """Whether the installed python-can packs frames as the table above says (each ID encoding, both ID types)."""
    for arb, ext in ((0x5A, False), (0xA5, False), (0x7A5, False), (0x1ABCDEF, True), (0x3, True)):
        for n in (0, MAX_DATA):
            msg = can.Message(timestamp=1.5, arbitration_id=arb, is_extended_id=ext, data=bytes(range(1, n + 1)))
            datagram = pack_message(msg)
            got = _unpack_lean(datagram, msg.timestamp)
            if _pack_lean(msg) != datagram or got is None or not got.equals(msg, check_direction=False):
                return False
    return True


def _never(datagram: bytes, timestamp: float) -> None:
    """unpack_canonical where python-can's layout is not the expected one: every datagram takes unpack_any."""
    return None


#: Whether the fast paths are in use (python-can packs as expected); kernel_filter.py reads its offsets then too.
CANONICAL = layout_matches()
if CANONICAL:
    pack, unpack_canonical = _pack_lean, _unpack_lean
else:
    log.warning("udp_multicast: python-can's datagram layout is not the expected one; packing and unpacking "
                "with python-can's own functions (slower), no kernel receive filter")
    pack, unpack_canonical = pack_message, _never
