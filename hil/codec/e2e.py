"""End-to-end (E2E) protection of CAN frames: CRC-8 and alive counter, as a profile per message.

Profiles (:class:`E2EProfile`, one per message, written in the signal map)::

    counter and CRC   the VCCS bus: CRC-8 in byte 0, a 4-bit alive counter in the low nibble of byte 1
    counter only      many rigs' valve and encoder frames: repeats and losses caught, corruption not
    CRC only          corruption caught, a repeated frame is new data
    none              taken as it comes

CRC
    CRC-8, not reflected, initial value 0xFF, final XOR 0xFF, with one of two
    polynomials (:data:`CRC8_ALGORITHMS`, the two of AUTOSAR's CRC routines):
    SAE J1850, 0x1D (Crc_CalculateCRC8, check ``crc8(b"123456789") == 0x4B``),
    the default, and 0x2F (Crc_CalculateCRC8H2F, check 0xDF, E2E Profile 2's).
    The CRC is affine over GF(2) (:func:`crc8_weights`), so
    :func:`frame_crc_chunks` gives a frame's CRC in three or four table
    look-ups on the frame's integer, the way the codec computes it per frame.

What the CRC covers
    The Data ID, then every payload byte but the CRC's own, in order.  The CRC
    fills one whole byte, any byte of the frame (byte 0 on the VCCS bus).  The
    Data ID is the 11-bit arbitration ID as two bytes, little endian (low
    byte first), a 29-bit one as four, unless the profile gives a 16-bit
    ``data_id`` (two bytes, low first, as AUTOSAR Profile 1's DataIDMode
    "both").  It is not sent, but sender and receiver both include it, so a
    frame whose payload is valid for one message but arrives with a different
    ID (masquerading, mis-routing, a wrong ID in a gateway table) fails the
    CRC check.

Where this differs from AUTOSAR's profiles
    This is *not* a conforming implementation of AUTOSAR E2E Profile 1 or 2.
    It takes their CRCs and Data ID placement, and the counter uses every
    value of its width (Profile 1 reserves 15; Profile 2's Data ID list per
    counter value is not implemented).  The receiver check is the three-way
    classification below with Profile 1's growing window (a frame rejected
    before its counter was read lets the next counter step one more, as
    MaxDeltaCounter grows with each check cycle without valid data), not the
    whole Profile 1 state machine (no SyncCounter, no
    NoNewOrRepeatedDataCounter).

Alive counter
    The sender increments the counter by one for every frame it sends and
    wraps 15 -> 0 (:class:`AliveCounter`).  The receiver compares each
    counter it receives with the last one (:func:`classify_counter`,
    :class:`CounterMonitor`):

    * ``OK``       - the counter advanced by 1..``max_delta`` (mod 16);
    * ``REPEATED`` - the counter did not change (a frame was repeated, or
      the sender is stuck);
    * ``SKIPPED``  - the counter advanced by more than ``max_delta`` (frames
      were lost).

    With the default ``max_delta=1`` any lost frame is reported.  After a
    repeat or a skip the monitor resynchronises to the received value, so the
    next correct frame is accepted again.  A frame rejected before its counter
    was read (CRC, range, DLC: :meth:`CounterMonitor.note_lost`) widens the
    next check by one, so the first good frame after it is accepted: one
    corrupt frame costs one rejection, not two.  The first frame after a reset
    is always accepted.
"""

from __future__ import annotations

import functools
from enum import StrEnum
from typing import NamedTuple

__all__ = [
    "CRC8_POLY",
    "CRC8_INIT",
    "CRC8_XOR_OUT",
    "CRC8_ALGORITHMS",
    "COUNTER_MODULUS",
    "crc8",
    "crc8_weights",
    "frame_crc",
    "frame_crc_chunks",
    "data_id_bytes",
    "CounterStatus",
    "E2EProfile",
    "classify_counter",
    "check_counter_params",
    "AliveCounter",
    "CounterMonitor",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF

#: The CRC-8 algorithms a message's E2E may name, by polynomial; both not reflected, initial value 0xFF and final
#: XOR 0xFF, as AUTOSAR's CRC routines define them (Crc_CalculateCRC8: SAE J1850, check 0x4B; Crc_CalculateCRC8H2F:
#: polynomial 0x2F, check 0xDF, the CRC of E2E Profile 2).
CRC8_ALGORITHMS: dict[str, int] = {"crc8_sae_j1850": CRC8_POLY, "crc8h2f": 0x2F}

#: Number of distinct alive counter values (4-bit counter: 0..15).
COUNTER_MODULUS = 16


def _build_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


@functools.cache
def _table(poly: int) -> tuple[int, ...]:
    """The byte table of polynomial ``poly``, built once. A tuple: immutable, and indexing is as fast as a list."""
    return _build_table(poly)


_TABLE: tuple[int, ...] = _table(CRC8_POLY)


def crc8(data: bytes | bytearray | memoryview, start: int = CRC8_INIT, *, poly: int = CRC8_POLY) -> int:
    """CRC-8 of ``data``: SAE J1850, or another of :data:`CRC8_ALGORITHMS` by ``poly``.

    ``start`` is the register value before the first byte (the initial value,
    0xFF).  The result has the final XOR (0xFF) applied.  To continue a CRC
    over several pieces, pass the previous result with the final XOR undone::

        crc8(a + b) == crc8(b, start=crc8(a) ^ CRC8_XOR_OUT)
    """
    table = _TABLE if poly == CRC8_POLY else _table(poly)
    crc = start
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ CRC8_XOR_OUT


@functools.cache
def crc8_weights(length: int, poly: int = CRC8_POLY) -> tuple[bytes, ...]:
    """What each byte of a ``length``-byte message adds to its CRC-8, one 256-byte table per position.

    CRC-8 without reflection is affine over GF(2): the register after a byte
    is ``_TABLE[register ^ byte]`` and ``_TABLE`` is linear (``_TABLE[a ^ b] ==
    _TABLE[a] ^ _TABLE[b]``), so byte ``i`` of the message reaches the result
    through ``length - i`` table steps, whatever the other bytes are::

        crc8(data, start) == crc8(bytes(length), start) ^ w[0][data[0]] ^ ... ^ w[-1][data[-1]]

    :func:`frame_crc_chunks` builds on this to look the CRC of a frame up in a
    few tables instead of looping over its bytes.  Cached per length.
    """
    if length < 0:
        raise ValueError(f"length must be >= 0, got {length}")
    table = _table(poly)
    steps = [bytes(range(256))]  # steps[k][b]: byte b after k table steps
    for _ in range(length):
        steps.append(bytes(table[b] for b in steps[-1]))
    return tuple(steps[length - i] for i in range(length))


def data_id_bytes(arbitration_id: int, *, extended: bool = False) -> bytes:
    """The bytes that stand for the arbitration ID in the CRC (little endian).

    Two bytes for an 11-bit ID, four bytes for a 29-bit (``extended``) ID.
    """
    if extended:
        if not 0 <= arbitration_id <= 0x1FFFFFFF:
            raise ValueError(f"29-bit arbitration ID out of range: {arbitration_id:#x}")
        return arbitration_id.to_bytes(4, "little")
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"11-bit arbitration ID out of range: {arbitration_id:#x}")
    return arbitration_id.to_bytes(2, "little")


def frame_crc(
    arbitration_id: int,
    payload: bytes | bytearray | memoryview,
    *,
    extended: bool = False,
    crc_byte: int = 0,
    data_id: int | None = None,
    poly: int = CRC8_POLY,
) -> int:
    """E2E CRC of a frame: CRC-8 over the Data ID bytes, then every payload byte but the CRC's own.

    ``payload`` is the whole frame payload including byte ``crc_byte`` (whose
    value is ignored: it is where the CRC goes).  The Data ID is the
    arbitration ID (:func:`data_id_bytes`) unless ``data_id`` gives one of 16
    bits, low byte first.  ``poly``: the algorithm (:data:`CRC8_ALGORITHMS`).
    A payload without room for the CRC raises ``ValueError``.
    """
    if not 0 <= crc_byte < len(payload):
        raise ValueError(f"payload must hold the CRC in byte {crc_byte}, it has {len(payload)} bytes")
    state = crc8(_id_bytes(arbitration_id, extended, data_id), poly=poly) ^ CRC8_XOR_OUT
    return crc8(bytes(payload[:crc_byte]) + bytes(payload[crc_byte + 1:]), start=state, poly=poly)


def _id_bytes(arbitration_id: int, extended: bool, data_id: int | None) -> bytes:
    if data_id is None:
        return data_id_bytes(arbitration_id, extended=extended)
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"a Data ID has 16 bits, got {data_id:#x}")
    return data_id.to_bytes(2, "little")


#: widest chunk of a frame's bits one look-up table covers (2**19 bytes)
_CHUNK_BITS = 19


@functools.cache
def frame_crc_chunks(dlc: int, byteorder: str, crc_byte: int = 0,
                     poly: int = CRC8_POLY) -> tuple[tuple[int, int, bytes], ...]:
    """The E2E CRC of a frame from its integer in a few table look-ups (no loop over its bytes).

    With ``v = int.from_bytes(payload, byteorder)`` for a payload of ``dlc``
    bytes and ``((s0, m0, t0), (s1, m1, t1), ...)`` what this returns::

        frame_crc(id, payload) == (frame_crc(id, bytes(dlc)) ^ t0[(v >> s0) & m0] ^ t1[(v >> s1) & m1] ^ ...)

    whatever byte ``crc_byte`` holds (the same ``crc_byte`` and ``poly`` on
    both sides).  The chunks split the bits of the covered payload bytes (all
    but the CRC's) in the integer into runs of consecutive bits, at most
    19 bits a chunk, the wider chunks first: three for 8 bytes with the CRC in
    byte 0 (19, 19 and 18 bits, 1.25 MB together), four where the CRC byte
    splits the rest.  An entry of a table is the XOR of what the chunk's set
    bits add to the CRC (:func:`crc8_weights`), built by doubling, bit by bit,
    with ``bytes.translate``: a few ms, once per layout.
    """
    if not 1 <= dlc <= 64 or byteorder not in ("little", "big"):
        raise ValueError(f"frame_crc_chunks: 1..64 bytes and byte order 'little' or 'big', got {dlc}, {byteorder!r}")
    if not 0 <= crc_byte < dlc:
        raise ValueError(f"frame_crc_chunks: the CRC byte must be one of the {dlc} bytes, got {crc_byte}")
    weights = crc8_weights(dlc - 1, poly)  # weights[j]: the j-th covered payload byte

    def byte_of(p: int) -> int:
        return p // 8 if byteorder == "little" else dlc - 1 - p // 8

    def weight_of_bit(p: int) -> int:
        byte = byte_of(p)
        return weights[byte - (byte > crc_byte)][1 << (p % 8)]

    runs: list[list[int]] = []  # consecutive covered bit positions of the integer
    for p in range(8 * dlc):
        if byte_of(p) == crc_byte:
            continue
        if runs and runs[-1][-1] == p - 1:
            runs[-1].append(p)
        else:
            runs.append([p])
    chunks = []
    for run in runs:
        n = -(-len(run) // _CHUNK_BITS)
        pos = run[0]
        for k in range(n):
            width = (len(run) + n - 1 - k) // n  # the wider chunks first, together the run
            table = b"\0"
            for p in range(pos, pos + width):
                w = weight_of_bit(p)
                table += table.translate(bytes(x ^ w for x in range(256)))
            chunks.append((pos, (1 << width) - 1, table))
            pos += width
    return tuple(chunks)


class E2EProfile(NamedTuple):
    """One message's E2E protection, as :class:`hil.codec.Codec` applies and checks it: the CRC signal (None: no
    CRC) and the alive counter signal (None: no counter), the CRC's algorithm (a key of :data:`CRC8_ALGORITHMS`)
    and its Data ID (None: the arbitration ID, as bytes of :func:`data_id_bytes`; else 16 bits, low byte first)."""

    crc: str | None
    counter: str | None
    algorithm: str = "crc8_sae_j1850"
    data_id: int | None = None


class CounterStatus(StrEnum):
    """Result of the receiver-side alive counter check."""

    OK = "ok"
    REPEATED = "repeated"
    SKIPPED = "skipped"


def classify_counter(
    received: int,
    last: int | None,
    max_delta: int = 1,
    modulus: int = COUNTER_MODULUS,
) -> CounterStatus:
    """Classify a received alive counter against the last one.

    ``last=None`` means there is no previous frame (start-up, after a reset):
    the frame is ``OK``.  Otherwise ``delta = (received - last) mod modulus``
    is ``0`` -> ``REPEATED``, ``1..max_delta`` -> ``OK``, larger ->
    ``SKIPPED``.  The wrap 15 -> 0 is a delta of 1.
    """
    if last is None:
        return CounterStatus.OK
    delta = (received - last) % modulus
    if delta == 0:
        return CounterStatus.REPEATED
    if delta <= max_delta:
        return CounterStatus.OK
    return CounterStatus.SKIPPED


def check_counter_params(max_delta: int, modulus: int) -> None:
    """Raise ``ValueError`` unless ``modulus >= 2`` and ``1 <= max_delta < modulus`` (what a counter check needs)."""
    if modulus < 2:
        raise ValueError(f"counter modulus must be >= 2, got {modulus}")
    if not 1 <= max_delta < modulus:
        raise ValueError(f"max_delta must be in 1..{modulus - 1}, got {max_delta}")


class AliveCounter:
    """Sender-side alive counter: 0, 1, ..., modulus-1, 0, ...

    ``next()`` returns the value for the frame being sent now and advances.
    """

    __slots__ = ("_value", "_modulus")

    def __init__(self, start: int = 0, modulus: int = COUNTER_MODULUS) -> None:
        if modulus < 2:
            raise ValueError(f"counter modulus must be >= 2, got {modulus}")
        if not 0 <= start < modulus:
            raise ValueError(f"start must be in 0..{modulus - 1}, got {start}")
        self._value = start
        self._modulus = modulus

    @property
    def value(self) -> int:
        """The value the next call to :meth:`next` will return."""
        return self._value

    @property
    def modulus(self) -> int:
        return self._modulus

    def next(self) -> int:
        value = self._value
        self._value = (value + 1) % self._modulus
        return value

    __next__ = next

    def __iter__(self) -> AliveCounter:
        return self

    def reset(self, start: int = 0) -> None:
        if not 0 <= start < self._modulus:
            raise ValueError(f"start must be in 0..{self._modulus - 1}, got {start}")
        self._value = start


class CounterMonitor:
    """Receiver-side alive counter check for one message stream.

    :meth:`check` classifies the received counter (see
    :func:`classify_counter`) and then remembers it, also after a repeat or a
    skip, so that the following good frame is ``OK`` again.  Feed it only
    frames that passed the CRC and other checks, so that a corrupted frame
    cannot disturb the state; tell it of each corrupted one with
    :meth:`note_lost` (the next check allows one more step per such frame).
    """

    __slots__ = ("_last", "_max_delta", "_modulus", "_lost")

    def __init__(self, max_delta: int = 1, modulus: int = COUNTER_MODULUS) -> None:
        check_counter_params(max_delta, modulus)
        self._last: int | None = None
        self._max_delta = max_delta
        self._modulus = modulus
        self._lost = 0

    @property
    def last(self) -> int | None:
        return self._last

    @property
    def max_delta(self) -> int:
        return self._max_delta

    def check(self, received: int) -> CounterStatus:
        status = classify_counter(received, self._last, self._max_delta + self._lost, self._modulus)
        self._last, self._lost = received, 0
        return status

    def note_lost(self) -> None:
        """A frame of this stream rejected before its counter was read: the next check allows one step more."""
        self._lost += 1

    def reset(self) -> None:
        """Forget the last counter: the next frame is accepted whatever its value."""
        self._last, self._lost = None, 0
