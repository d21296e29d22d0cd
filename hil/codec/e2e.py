"""End-to-end (E2E) protection of VCCS CAN frames: CRC-8 and alive counter.

Frame layout (the same placement as AUTOSAR E2E Profile 1)::

    byte 0          CRC-8
    byte 1 bits 0-3 alive counter 0..15 (low nibble of byte 1)
    bytes 1..DLC-1  application data (counter nibble included)

CRC
    CRC-8 SAE J1850: polynomial 0x1D, initial value 0xFF, final XOR 0xFF, not
    reflected.  Check value: ``crc8(b"123456789") == 0x4B``.  The CRC is
    affine over GF(2) (:func:`crc8_weights`), so :func:`frame_crc_chunks` gives
    a frame's CRC in three table look-ups on the frame's integer, the way the
    codec computes it per frame.

What the CRC covers
    The 11-bit arbitration ID as two bytes, little endian (low byte first),
    followed by payload bytes 1..DLC-1.  Byte 0 is the CRC itself and is not
    covered.  The ID plays the role of the AUTOSAR "Data ID": it is not sent
    as part of the data, but sender and receiver both include it in the CRC.
    So a frame whose payload is valid for one message but arrives with a
    different ID (masquerading, mis-routing, a wrong ID in a gateway table)
    fails the CRC check.  29-bit IDs are covered as four bytes, little endian
    (``frame_crc(..., extended=True)``); the VCCS bus uses 11-bit IDs only.

Where this differs from Profile 1
    This is *not* a conforming implementation of AUTOSAR E2E Profile 1.  It
    uses the same placement of CRC and counter and the same CRC polynomial,
    but the Data ID is the CAN ID and is not configured separately (there is
    no DataIDMode), and the counter uses all 16 values 0..15 (Profile 1
    reserves 15).  The receiver check is the three-way classification below
    with Profile 1's growing window (a frame rejected before its counter was
    read lets the next counter step one more, as MaxDeltaCounter grows with
    each check cycle without valid data), not the whole Profile 1 state
    machine (no SyncCounter, no NoNewOrRepeatedDataCounter).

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

__all__ = [
    "CRC8_POLY",
    "CRC8_INIT",
    "CRC8_XOR_OUT",
    "COUNTER_MODULUS",
    "crc8",
    "crc8_weights",
    "frame_crc",
    "frame_crc_chunks",
    "data_id_bytes",
    "CounterStatus",
    "classify_counter",
    "check_counter_params",
    "AliveCounter",
    "CounterMonitor",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF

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


#: Built once at import. A tuple: immutable, and indexing is as fast as a list.
_TABLE: tuple[int, ...] = _build_table(CRC8_POLY)


def crc8(data: bytes | bytearray | memoryview, start: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850 of ``data``.

    ``start`` is the register value before the first byte (the initial value,
    0xFF).  The result has the final XOR (0xFF) applied.  To continue a CRC
    over several pieces, pass the previous result with the final XOR undone::

        crc8(a + b) == crc8(b, start=crc8(a) ^ CRC8_XOR_OUT)
    """
    table = _TABLE
    crc = start
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ CRC8_XOR_OUT


@functools.cache
def crc8_weights(length: int) -> tuple[bytes, ...]:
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
    steps = [bytes(range(256))]  # steps[k][b]: byte b after k table steps
    for _ in range(length):
        steps.append(bytes(_TABLE[b] for b in steps[-1]))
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
) -> int:
    """E2E CRC of a frame: CRC-8 over the ID bytes, then ``payload[1:]``.

    ``payload`` is the whole frame payload including byte 0 (whose value is
    ignored: it is where the CRC goes).  An empty payload has no room for the
    CRC and raises ``ValueError``.
    """
    if len(payload) < 1:
        raise ValueError("payload must have at least one byte (byte 0 holds the CRC)")
    state = crc8(data_id_bytes(arbitration_id, extended=extended)) ^ CRC8_XOR_OUT
    return crc8(payload[1:], start=state)


@functools.cache
def frame_crc_chunks(dlc: int, byteorder: str) -> tuple[tuple[int, int, bytes], ...]:
    """The E2E CRC of a frame from its integer in three table look-ups (no loop over its bytes).

    With ``v = int.from_bytes(payload, byteorder)`` for a payload of ``dlc``
    bytes and ``((s0, m0, t0), (s1, m1, t1), (s2, m2, t2))`` what this returns::

        frame_crc(id, payload) == (frame_crc(id, bytes(dlc))
                                   ^ t0[(v >> s0) & m0] ^ t1[(v >> s1) & m1] ^ t2[(v >> s2) & m2])

    whatever byte 0 holds.  The three chunks split the bits of payload bytes
    1..dlc-1 in the integer (from bit 8 for "little", from bit 0 for "big");
    an entry of a table is the XOR of what the chunk's set bits add to the CRC
    (:func:`crc8_weights`).  A chunk of ``w`` bits has a table of ``2**w``
    bytes (DLC 8: 19, 19 and 18 bits, 1.25 MB together), built by doubling,
    bit by bit, with ``bytes.translate``: a few ms, once per DLC and byte order.
    """
    if not 1 <= dlc <= 8 or byteorder not in ("little", "big"):
        raise ValueError(f"frame_crc_chunks: DLC 1..8 and byte order 'little' or 'big', got {dlc}, {byteorder!r}")
    weights = crc8_weights(dlc - 1)  # weights[i]: payload byte i + 1

    def weight_of_bit(p: int) -> int:
        byte = p // 8 if byteorder == "little" else dlc - 1 - p // 8
        return weights[byte - 1][1 << (p % 8)]

    n_bits = 8 * (dlc - 1)
    chunks = []
    pos = 8 if byteorder == "little" else 0
    for k in range(3):
        width = (n_bits + 2 - k) // 3  # the wider chunks first, together n_bits
        table = b"\0"
        for p in range(pos, pos + width):
            w = weight_of_bit(p)
            table += table.translate(bytes(x ^ w for x in range(256)))
        chunks.append((pos, (1 << width) - 1, table))
        pos += width
    return tuple(chunks)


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
