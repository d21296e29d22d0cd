"""The codec's plain reference path: the per-message encode and decode as loops, no generated code.

The same functions as :mod:`hil.codec.framecode` makes, in the plainest form: the signals by
:func:`~hil.codec.framecode.pack_checked` and a decode loop (shift, mask, sign extension, range check,
``raw * scale + offset``), the E2E CRC by :func:`hil.codec.e2e.frame_crc` (the byte loop, not the
look-up tables), the frame by ``can.Message(...)``.  ``VCCS_HIL_FRAMECODE=0`` makes every
:class:`~hil.codec.Codec` use it (``hil.codec.compile.GENERATED``), and CI runs the codec's tests so
(scripts/test): the two paths answer the same tests.  About twice as slow; a way to rule the generated code
out when a frame looks wrong.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import can

from hil.codec.e2e import CounterStatus, classify_counter, frame_crc
from hil.codec.framecode import Decoder, Frame, Layout, pack_checked

__all__ = ["make_decoder", "make_encoder"]

_COUNTER_REASON = {CounterStatus.REPEATED: "counter_repeat", CounterStatus.SKIPPED: "counter_skip"}


def _payload(value: int, frame: Frame) -> bytearray:
    return bytearray(value.to_bytes(frame.dlc, frame.byteorder))


def _crc(payload: bytes | bytearray, frame: Frame) -> int:
    """The frame's E2E CRC by the byte loop, on the message's profile (CRC byte, algorithm, Data ID)."""
    seal = frame.seal
    return frame_crc(frame.frame_id, payload, extended=frame.extended, crc_byte=seal.crc_byte, data_id=seal.data_id,
                     poly=seal.crc_poly)


def make_encoder(name: str, layouts: Mapping[str, Layout | None], frame: Frame,
                 dbc: str) -> Callable[[Mapping[str, float]], can.Message]:
    """``encode(signals)`` of message ``name``, as :func:`hil.codec.framecode.make_encoder`'s."""
    seal = frame.seal
    counter = 0

    def encode(signals: Mapping[str, float]) -> can.Message:
        nonlocal counter
        value = pack_checked(layouts, signals, name, dbc)
        if seal is not None and seal.has_counter:
            value |= counter << seal.counter_shift
            counter = (counter + 1) & seal.counter_mask
        if seal is not None and seal.has_crc:
            value |= _crc(_payload(value, frame), frame) << seal.crc_shift
        return can.Message(arbitration_id=frame.frame_id, is_extended_id=frame.extended, dlc=frame.dlc,
                           data=_payload(value, frame), is_fd=frame.fd, bitrate_switch=frame.fd, is_rx=False)

    return encode


def make_decoder(name: str, signals: Sequence[Layout], frame: Frame, max_delta: int) -> Decoder:
    """``(decode, reset, lost)`` of message ``name``, as :func:`hil.codec.framecode.make_decoder`'s: the values in
    DBC order, or the first reason to reject the payload of "crc", "range", "counter_repeat", "counter_skip";
    each frame rejected before its counter was read widens the next counter check by one."""
    seal = frame.seal
    last: int | None = None
    lost = 0

    def decode(data: bytes | bytearray) -> dict[str, float] | str:
        nonlocal last, lost
        counted = seal is not None and seal.has_counter
        if seal is not None and seal.has_crc and data[seal.crc_byte] != _crc(data, frame):
            lost += counted
            return "crc"
        value = int.from_bytes(data, frame.byteorder)
        out: dict[str, float] = {}
        for s in signals:
            raw = (value >> s.shift) & s.mask
            if s.signed and raw & (1 << (s.bits - 1)):
                raw -= 1 << s.bits
            if raw < s.raw_lo or raw > s.raw_hi:
                lost += counted
                return "range"
            out[s.name] = raw * s.scale + s.offset
        if counted:
            counter = (value >> seal.counter_shift) & seal.counter_mask
            prev, last = last, counter
            allowed, lost = max_delta + lost, 0
            if prev is not None and not 0 < (counter - prev) & seal.counter_mask <= allowed:
                return _COUNTER_REASON[classify_counter(counter, prev, allowed, seal.counter_mask + 1)]
        return out

    def reset() -> None:
        nonlocal last, lost
        last, lost = None, 0

    def note_lost() -> None:
        nonlocal lost
        lost += seal is not None and seal.has_counter

    return decode, reset, note_lost
