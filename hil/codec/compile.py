"""One DBC message compiled for the codec's hot path: its signals' layouts, its E2E seal, its generated code.

:class:`hil.codec.Codec` compiles every message of its DBC once, here, into a
:class:`CompiledMessage`: the checks of the supported subset (classical CAN up
to 8 bytes or CAN FD up to 64, integer signals with linear scaling, one byte
order per message), each signal's raw limits, the E2E profile bound to the
layout (:class:`hil.codec.framecode.Seal`) and the per-message ``encode`` and
``decode`` functions (generated, or the plain reference path).
"""
from __future__ import annotations

import math
import os

import cantools

from hil.codec import plain
from hil.codec.e2e import CRC8_ALGORITHMS, E2EProfile, check_counter_params, frame_crc, frame_crc_chunks
from hil.codec.framecode import Frame, Layout, Seal, bit_limits, make_decoder, make_encoder

__all__ = ["FD_LENGTHS", "GENERATED", "CompiledMessage", "compile_message"]

#: The payload lengths a CAN FD frame may have (ISO 11898-1: DLC 9..15 stand for 12 to 64 bytes).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Whether codecs use the generated code of hil.codec.framecode (environment ``VCCS_HIL_FRAMECODE``, default on)
#: or the plain reference path of hil.codec.plain (``VCCS_HIL_FRAMECODE=0``: CI runs the codec's tests so)
GENERATED = os.environ.get("VCCS_HIL_FRAMECODE", "1").strip() not in ("0", "false", "no", "off")

# Relative tolerance (in raw steps) when turning DBC physical limits into raw
# limits, so that e.g. 0.5 / 1e-6 = 500000.00000000006 still gives 500000.
_RAW_EPS = 1e-6


class CompiledMessage:
    """Everything the hot path needs for one message, precompiled."""

    __slots__ = (
        "name",
        "frame_id",
        "extended",
        "dlc",
        "fd",
        "e2e",
        "seal",
        "byteorder",
        "counter_shift",
        "counter_mask",
        "tx_signals",
        "layouts",
        "encode",
        "decode",
        "reset_rx",
        "lost_rx",
        "cantools_message",
        "cycle_time_s",
    )


def _linear(scale: float, offset: float) -> tuple[float, float]:
    """Scale/offset as cantools uses them (ints for integer conversions)."""
    if float(scale).is_integer() and float(offset).is_integer():
        return int(scale), int(offset)
    return scale, offset



def compile_message(cm: cantools.database.Message, e2e_wanted: bool | tuple | None, *,
                    default_e2e: tuple[str | None, str | None], max_counter_delta: int,
                    dbc_path: str) -> CompiledMessage:
    """Message ``cm`` of the DBC at ``dbc_path`` compiled, E2E by ``e2e_wanted`` (False, True, a profile or
    None: on when it has the ``default_e2e`` signals); ValueError naming the message for what is unsupported."""
    return _Compiler(dbc_path, default_e2e, max_counter_delta).compile(cm, e2e_wanted)


class _Compiler:
    """The settings every message of one codec is compiled with."""

    def __init__(self, dbc_path: str, default_e2e: tuple[str | None, str | None], max_counter_delta: int) -> None:
        self.dbc_path, self.default_e2e, self.max_counter_delta = dbc_path, default_e2e, max_counter_delta

    def _fail(self, cm: cantools.database.Message, what: str) -> ValueError:
        return ValueError(f"{self.dbc_path}: message {cm.name!r} ({cm.frame_id:#x}): {what}")


    def compile(self, cm: cantools.database.Message, e2e_wanted: bool | tuple | None) -> CompiledMessage:
        if cm.length > (64 if cm.is_fd else 8) or (cm.is_fd and cm.length not in FD_LENGTHS):
            raise self._fail(cm, f"{cm.length} bytes: a classical CAN message has 0..8, a CAN FD one "
                                 f"{', '.join(map(str, FD_LENGTHS))}")
        if cm.is_multiplexed() or cm.is_container:
            raise self._fail(cm, "multiplexed/container messages are not supported")
        orders = {s.byte_order for s in cm.signals}
        if len(orders) > 1:
            raise self._fail(cm, "signals in both byte orders; one message must use one byte order")
        for s in cm.signals:
            if s.is_float:
                raise self._fail(cm, f"signal {s.name!r}: float signals are not supported")

        sig = {s.name: s for s in cm.signals}
        profile = E2EProfile(*e2e_wanted) if isinstance(e2e_wanted, tuple) else E2EProfile(*self.default_e2e)
        named = [n for n in (profile.crc, profile.counter) if n is not None]
        has_e2e_signals = bool(named) and all(n in sig for n in named)
        e2e_on = has_e2e_signals if e2e_wanted is None else bool(e2e_wanted)

        m = CompiledMessage()
        m.name = cm.name
        m.frame_id = cm.frame_id
        m.extended = bool(cm.is_extended_frame)
        m.dlc = cm.length
        m.fd = bool(cm.is_fd)
        m.byteorder = "big" if orders == {"big_endian"} else "little"
        m.e2e = e2e_on
        m.cantools_message = cm
        m.cycle_time_s = cm.cycle_time / 1000.0 if cm.cycle_time else None
        m.counter_shift = 0
        m.counter_mask = 0
        m.seal = None

        skip_tx: set[str] = set()
        seal = None
        if e2e_on:
            if not has_e2e_signals:
                wanted = "/".join(repr(n) for n in named) or "(none named)"
                raise self._fail(cm, f"E2E requested but signals {wanted} missing (it has {', '.join(sig)})")
            seal = self._seal(cm, m, profile, sig)
            m.seal = seal
            if seal.has_counter:
                m.counter_shift, m.counter_mask = seal.counter_shift, seal.counter_mask
            skip_tx = set(named)

        layouts = []
        for s in cm.signals:
            bit_lo, bit_hi = bit_limits(s.length, s.is_signed)
            if s.scale == 0:
                raise self._fail(cm, f"signal {s.name!r}: scale 0")
            scale, offset = _linear(s.scale, s.offset)
            # Physical limits: the DBC min/max where given, else what the bits hold.
            phys_a, phys_b = bit_lo * scale + offset, bit_hi * scale + offset
            phys_lo = s.minimum if s.minimum is not None else min(phys_a, phys_b)
            phys_hi = s.maximum if s.maximum is not None else max(phys_a, phys_b)
            if phys_lo > phys_hi:
                raise self._fail(cm, f"signal {s.name!r}: minimum {phys_lo} > maximum {phys_hi}")
            ra, rb = sorted(((phys_lo - offset) / scale, (phys_hi - offset) / scale))
            raw_lo = max(bit_lo, math.ceil(ra - _RAW_EPS))
            raw_hi = min(bit_hi, math.floor(rb + _RAW_EPS))
            if raw_lo > raw_hi:
                raise self._fail(cm, f"signal {s.name!r}: no raw value lies in [{phys_lo}, {phys_hi}]")
            layouts.append(Layout(s.name, self._shift(s, m.dlc), s.length, bool(s.is_signed), scale, offset,
                                  phys_lo, phys_hi, raw_lo, raw_hi))
        m.layouts = {lay.name: lay for lay in layouts}
        m.tx_signals = {lay.name: None if lay.name in skip_tx else lay for lay in layouts}
        frame = Frame(m.frame_id, m.extended, m.dlc, m.byteorder, seal, m.fd)
        encoder, decoder = (make_encoder, make_decoder) if GENERATED else (plain.make_encoder, plain.make_decoder)
        m.encode = encoder(m.name, m.tx_signals, frame, self.dbc_path)
        m.decode, m.reset_rx, m.lost_rx = decoder(m.name, layouts, frame, self.max_counter_delta)
        return m

    def _seal(self, cm: cantools.database.Message, m: CompiledMessage, profile: E2EProfile,
              sig: dict[str, cantools.database.Signal]) -> Seal:
        """The E2E of message ``m`` by its ``profile``: the alive counter and the CRC-8 where it names them. The CRC
        fills one whole byte (any byte: AUTOSAR profiles 1 and 2 put it in byte 0, many rigs in the last) and covers
        the Data ID and every other payload byte; the counter lies outside it."""
        crc = sig[profile.crc] if profile.crc is not None else None
        cnt = sig[profile.counter] if profile.counter is not None else None
        if profile.algorithm not in CRC8_ALGORITHMS:
            raise self._fail(cm, f"CRC algorithm {profile.algorithm!r}: expected one of {', '.join(CRC8_ALGORITHMS)}")
        if profile.data_id is not None and not 0 <= profile.data_id <= 0xFFFF:
            raise self._fail(cm, f"Data ID {profile.data_id!r}: expected 16 bits (0..0xFFFF)")
        crc_byte = crc_shift = None
        if crc is not None:
            crc_shift = self._shift(crc, m.dlc)
            if (crc_shift % 8, crc.length, crc.is_signed, crc.scale, crc.offset) != (0, 8, False, 1, 0):
                raise self._fail(cm, f"{crc.name!r} must be an unscaled 8 bit unsigned signal filling one byte")
            crc_byte = crc_shift // 8 if m.byteorder == "little" else m.dlc - 1 - crc_shift // 8
        counter_shift = counter_mask = None
        if cnt is not None:
            counter_shift = self._shift(cnt, m.dlc)
            in_crc = crc_shift is not None and counter_shift < crc_shift + 8 and crc_shift < counter_shift + cnt.length
            if cnt.is_signed or (cnt.scale, cnt.offset) != (1, 0) or in_crc or cnt.length < 2:
                where = f" outside byte {crc_byte} (the CRC's)" if crc is not None else ""
                raise self._fail(cm, f"{cnt.name!r} must be an unscaled unsigned signal of >= 2 bits{where}")
            modulus = 1 << cnt.length
            check_counter_params(self.max_counter_delta, modulus)
            counter_mask = modulus - 1
        if crc is None:
            return Seal(counter_shift, counter_mask, None, None, None)
        poly = CRC8_ALGORITHMS[profile.algorithm]
        zero = frame_crc(cm.frame_id, bytes(m.dlc), extended=m.extended, crc_byte=crc_byte, data_id=profile.data_id,
                         poly=poly)
        return Seal(counter_shift, counter_mask, zero, frame_crc_chunks(m.dlc, m.byteorder, crc_byte, poly), crc_shift,
                    crc_byte, poly, profile.data_id)

    @staticmethod
    def _shift(s: cantools.database.Signal, dlc: int) -> int:
        """Position of the signal's LSB in the frame's integer (little or big endian, by byte order).

        cantools (strict) has already checked that the signal lies inside the frame.
        """
        if s.byte_order == "little_endian":
            return s.start
        return (dlc - 1 - s.start // 8) * 8 + s.start % 8 - (s.length - 1)  # Motorola: start is the MSB
