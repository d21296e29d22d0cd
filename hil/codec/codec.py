"""CAN codec for the VCCS bus: DBC signals <-> ``can.Message`` with E2E protection.

One :class:`Codec` serves both sides of the bus (controller and plant emulator).  It loads the DBC
with cantools once, checks it, and compiles every message: each signal into a
:class:`~hil.codec.framecode.Layout`, the message into generated ``encode`` and ``decode`` functions
(:mod:`hil.codec.framecode`) and, with E2E, the CRC look-up tables.  No cantools call on the hot path.
Decode never raises: it returns the values or counts the reason it rejects a frame
(:data:`REJECT_REASONS`, in the order they are checked).  The supported DBC subset (classical CAN,
integer signals with linear scaling, one byte order per message), the bit positions, the E2E
semantics and the thread rules: docs/codec.md.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

import can
import cantools

from hil.codec.e2e import CRC8_ALGORITHMS, E2EProfile, check_counter_params, frame_crc, frame_crc_chunks
from hil.codec import plain
from hil.codec.framecode import Frame, Layout, Seal, bit_limits, make_decoder, make_encoder

__all__ = ["FD_LENGTHS", "Codec", "REJECT_REASONS"]

#: Every reason under which :meth:`Codec.decode` may reject a frame.
REJECT_REASONS: tuple[str, ...] = (
    "unknown_id",
    "error_frame",
    "remote_frame",
    "fd_frame",
    "id_type",
    "dlc",
    "crc",
    "counter_repeat",
    "counter_skip",
    "range",
    "internal",
)

_UNKNOWN = "unknown"
#: The payload lengths a CAN FD frame may have (ISO 11898-1: DLC 9..15 stand for 12 to 64 bytes).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: Whether codecs use the generated code of hil.codec.framecode (environment ``VCCS_HIL_FRAMECODE``, default on)
#: or the plain reference path of hil.codec.plain (``VCCS_HIL_FRAMECODE=0``: CI runs the codec's tests so)
GENERATED = os.environ.get("VCCS_HIL_FRAMECODE", "1").strip() not in ("0", "false", "no", "off")
_from_bytes = int.from_bytes  # bound once: ``int.from_bytes`` looks the classmethod up on every call

# Relative tolerance (in raw steps) when turning DBC physical limits into raw
# limits, so that e.g. 0.5 / 1e-6 = 500000.00000000006 still gives 500000.
_RAW_EPS = 1e-6


class _Msg:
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


class Codec:
    """Encode and decode the messages of one DBC, with E2E protection.

    :param dbc_path: DBC file; loaded with ``cantools.database.load_file(...,
        strict=True)``.
    :param e2e: message name -> whether E2E (CRC + alive counter) is applied
        and checked: ``False``, ``True`` (with the signals ``crc_signal`` and
        ``counter_signal``) or a pair ``(crc signal, counter signal)`` naming
        that message's own signals, the CRC signal None for an alive counter
        without a CRC.  Messages not named get the default: on
        when the message has both ``crc_signal`` and ``counter_signal``, off
        otherwise.
    :param max_counter_delta: largest counter step still accepted (1: any
        lost frame is reported as ``counter_skip``).
    :param crc_signal: default name of the CRC signal (must be exactly byte 0,
        8 bit unsigned, unscaled).
    :param counter_signal: name of the alive counter signal (unsigned, not in
        byte 0); its width gives the counter modulus.
    """

    def __init__(
        self,
        dbc_path: str | os.PathLike[str],
        *,
        e2e: Mapping[str, bool | tuple[str, str]] | None = None,
        max_counter_delta: int = 1,
        crc_signal: str = "Crc",
        counter_signal: str = "Counter",
        database: cantools.database.Database | None = None,
    ) -> None:
        if type(max_counter_delta) is not int or max_counter_delta < 1:
            raise ValueError(f"max_counter_delta must be an int >= 1, got {max_counter_delta!r}")
        self.dbc_path = os.fspath(dbc_path)
        # ``database``: the file already parsed by the caller (the signal map's check), not parsed again
        db = database if database is not None else cantools.database.load_file(self.dbc_path, database_format="dbc",
                                                                                 strict=True)
        self._db = db
        self._e2e_default = (crc_signal, counter_signal)
        self._max_counter_delta = max_counter_delta

        by_name_db = {m.name: m for m in db.messages}
        seen: dict[tuple[int, bool], str] = {}
        for cm in db.messages:  # cantools keeps one of them by ID and warns; frames would go to the wrong message
            first = seen.setdefault((cm.frame_id, cm.is_extended_frame), cm.name)
            if first != cm.name:
                raise ValueError(f"{self.dbc_path}: messages {first} and {cm.name} have the same ID 0x{cm.frame_id:X}")
        e2e = dict(e2e) if e2e is not None else {}
        for name in e2e:
            if name not in by_name_db:
                raise ValueError(f"e2e: unknown message {name!r} (not in {self.dbc_path})")

        self._by_name: dict[str, _Msg] = {}
        self._std: dict[int, _Msg] = {}
        self._ext: dict[int, _Msg] = {}
        for cm in db.messages:
            m = self._compile(cm, e2e.get(cm.name))
            self._by_name[m.name] = m
            (self._ext if m.extended else self._std)[m.frame_id] = m

        self.names: tuple[str, ...] = tuple(self._by_name)
        #: the CAN FD messages of the DBC (a bus must carry FD frames for them)
        self.fd_names: tuple[str, ...] = tuple(n for n, m in self._by_name.items() if m.fd)
        #: accepted frames per message name
        self.accepted: dict[str, int] = dict.fromkeys(self.names, 0)
        #: rejected frames per (message name or "unknown", reason)
        self.rejected: dict[tuple[str, str], int] = {}
        #: (message name, reason) of the newest rejection (None before the first)
        self.last_rejection: tuple[str, str] | None = None

    # ------------------------------------------------------------------ setup

    def _fail(self, cm: cantools.database.Message, what: str) -> ValueError:
        return ValueError(f"{self.dbc_path}: message {cm.name!r} ({cm.frame_id:#x}): {what}")

    def _compile(self, cm: cantools.database.Message, e2e_wanted: bool | tuple | None) -> _Msg:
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
        profile = E2EProfile(*e2e_wanted) if isinstance(e2e_wanted, tuple) else E2EProfile(*self._e2e_default)
        named = [n for n in (profile.crc, profile.counter) if n is not None]
        has_e2e_signals = bool(named) and all(n in sig for n in named)
        e2e_on = has_e2e_signals if e2e_wanted is None else bool(e2e_wanted)

        m = _Msg()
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
        m.decode, m.reset_rx, m.lost_rx = decoder(m.name, layouts, frame, self._max_counter_delta)
        return m

    def _seal(self, cm: cantools.database.Message, m: _Msg, profile: E2EProfile,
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
            check_counter_params(self._max_counter_delta, modulus)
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

    # ------------------------------------------------------------- look-ups

    def _msg(self, name: str) -> _Msg:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"unknown message {name!r} (not in {self.dbc_path})") from None

    def frame_id(self, name: str) -> int:
        """Arbitration ID of message ``name``."""
        return self._msg(name).frame_id

    def key(self, name: str) -> tuple[int, bool]:
        """(arbitration ID, extended) of message ``name``: what a frame of it carries, and a receive filter."""
        m = self._msg(name)
        return m.frame_id, m.extended

    def message(self, name: str) -> cantools.database.Message:
        """The cantools message object for ``name``."""
        return self._msg(name).cantools_message

    def signal_range(self, message: str, signal: str) -> tuple[float, float]:
        """The physical values (DBC units) ``message.signal`` can carry and :meth:`encode` accepts: the DBC's
        minimum and maximum where given, else what its bits hold."""
        lay = self._msg(message).layouts[signal]
        return lay.phys_lo, lay.phys_hi

    def cycle_time_s(self, name: str) -> float | None:
        """``GenMsgCycleTime`` in seconds; None when not set or 0 (not cyclic)."""
        return self._msg(name).cycle_time_s

    def name_of(self, arbitration_id: int, extended: bool = False) -> str:
        """The message name of an arbitration ID, or "unknown"."""
        m = (self._ext if extended else self._std).get(arbitration_id)
        return m.name if m is not None else "unknown"

    def e2e_enabled(self, name: str) -> bool:
        """Whether E2E (an alive counter, a CRC or both, by the message's profile) is applied/checked for ``name``."""
        return self._msg(name).e2e

    def has_crc(self, name: str) -> bool:
        """Whether frames of ``name`` carry an E2E CRC."""
        seal = self._msg(name).seal
        return seal is not None and seal.has_crc

    def has_counter(self, name: str) -> bool:
        """Whether frames of ``name`` carry an E2E alive counter."""
        seal = self._msg(name).seal
        return seal is not None and seal.has_counter

    def crc_byte(self, name: str) -> int | None:
        """The payload byte of ``name`` that holds its E2E CRC; None without one."""
        seal = self._msg(name).seal
        return seal.crc_byte if seal is not None and seal.has_crc else None

    def _counted(self, msg: can.Message) -> _Msg:
        m = (self._ext if msg.is_extended_id else self._std)[msg.arbitration_id]
        if m.seal is None or not m.seal.has_counter:
            raise ValueError(f"{m.name}: {'E2E is off' if m.seal is None else 'its E2E profile has no counter'}, "
                             "the frame has no alive counter")
        return m

    def resealed(self, msg: can.Message, counter: int) -> bytearray:
        """The payload of ``msg`` (a frame of an E2E message with a counter, of its DLC) with alive counter
        ``counter`` and the CRC that goes with it, where the profile has one: a frame a sender with that counter
        would have sent (the fault injector's repeated or skipped counters)."""
        m = self._counted(msg)
        value = _from_bytes(msg.data, m.byteorder) & ~(m.counter_mask << m.counter_shift)
        value |= (counter & m.counter_mask) << m.counter_shift
        data = bytearray(value.to_bytes(m.dlc, m.byteorder))
        seal = m.seal
        if seal.has_crc:
            data[seal.crc_byte] = frame_crc(m.frame_id, data, extended=m.extended, crc_byte=seal.crc_byte,
                                            data_id=seal.data_id, poly=seal.crc_poly)
        return data

    def counter_modulus(self, name: str) -> int | None:
        """Number of alive counter values of an E2E message with a counter; None without one."""
        m = self._msg(name)
        return m.counter_mask + 1 if m.seal is not None and m.seal.has_counter else None

    def sent_counter(self, msg: can.Message) -> int:
        """The alive counter in a frame that :meth:`encode` built (ValueError if the message has no counter)."""
        m = self._counted(msg)
        return (_from_bytes(msg.data, m.byteorder) >> m.counter_shift) & m.counter_mask

    def counter_in(self, msg: can.Message) -> int | None:
        """The alive counter where a frame of an E2E message carries it, whatever else is wrong with the frame
        (a rejected one too); None when the frame is of no message of this codec with a counter or too short."""
        m = (self._ext if msg.is_extended_id else self._std).get(msg.arbitration_id)
        if m is None or m.seal is None or not m.seal.has_counter or msg.is_error_frame or msg.is_remote_frame \
                or len(msg.data) != m.dlc:
            return None
        return (_from_bytes(msg.data, m.byteorder) >> m.counter_shift) & m.counter_mask

    # ------------------------------------------------------------ statistics

    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def rejected_counts(self) -> dict[str, int]:
        """The rejected frames by ``"message/reason"``, sorted: the one form every summary and reply uses."""
        return {f"{m}/{r}": n for (m, r), n in sorted(self.rejected.items())}

    def reset_counters(self) -> None:
        """Clear the receive-side alive counter state of every message.

        The next frame of each message is accepted whatever its counter (use
        after a reconnect).  Statistics and sender counters are untouched.
        """
        for m in self._by_name.values():
            m.reset_rx()

    # --------------------------------------------------------------- encode

    def encode(self, name: str, signals: Mapping[str, float]) -> can.Message:
        """Build the frame for message ``name`` from physical ``signals``.

        Signals not given are sent as raw 0.  With E2E on, the alive counter
        and the CRC are filled in here.  Raises ``KeyError`` for an unknown message,
        ``ValueError`` for an unknown signal or a value outside the DBC
        min/max (NaN included) - saturate before calling.
        """
        try:
            m = self._by_name[name]
        except KeyError:
            m = self._msg(name)  # raises the KeyError that names the DBC file
        return m.encode(signals)

    # --------------------------------------------------------------- decode

    def decode(self, msg: can.Message) -> tuple[str, dict[str, float]] | None:
        """Check and decode a received frame.

        Returns ``(message name, {signal: physical value})`` - numbers, also
        for signals with a value table - or ``None`` when the frame is
        rejected (the reason is counted in :attr:`rejected`).  Never raises.
        """
        try:
            arb = msg.arbitration_id
            m = (self._ext if msg.is_extended_id else self._std).get(arb)
            if m is None or msg.is_error_frame or msg.is_remote_frame or msg.is_fd != m.fd:
                return self._reject_frame(msg)
            name = m.name
            data = msg.data
            dlc = m.dlc
            if msg.dlc != dlc or len(data) != dlc:
                m.lost_rx()  # its counter unread: the next one may step one more
                return self._reject(name, "dlc")
            out = m.decode(data)  # CRC, range and counter checks (hil/codec/framecode.py)
            if type(out) is str:
                return self._reject(name, out)
            accepted = self.accepted
            accepted[name] = accepted.get(name, 0) + 1
            return name, out
        except Exception:  # noqa: BLE001 - decode must never raise
            return self._reject(self._name_or_unknown(msg), "internal")

    def reject(self, name: str, reason: str) -> None:
        """Count a frame of ``name`` that a receiver rejected after decoding, for ``reason`` (its own check,
        e.g. the daemon's counter-against-clock check): with the codec's own reasons, in :attr:`rejected`."""
        self._reject(name, reason)

    def _reject(self, name: str, reason: str) -> None:
        key = self.last_rejection = (name, reason)
        rejected = self.rejected
        rejected[key] = rejected.get(key, 0) + 1
        return None

    def _reject_frame(self, msg: can.Message) -> None:
        """Slow path: error/remote/FD frame, or no message for this ID/type."""
        if msg.is_error_frame:
            return self._reject(_UNKNOWN, "error_frame")
        arb = msg.arbitration_id
        m = (self._ext if msg.is_extended_id else self._std).get(arb)
        other = (self._std if msg.is_extended_id else self._ext).get(arb)
        known = m if m is not None else other
        name = known.name if known is not None else _UNKNOWN
        if msg.is_remote_frame:
            return self._reject(name, "remote_frame")
        if m is not None and bool(msg.is_fd) != m.fd:  # a classical message as an FD frame, or the reverse
            return self._reject(name, "fd_frame")
        if m is None and other is not None:
            return self._reject(name, "id_type")
        if m is None:
            return self._reject(_UNKNOWN, "unknown_id")
        return self._reject(name, "internal")  # not reachable

    def _name_or_unknown(self, msg: object) -> str:
        try:
            m = self._std.get(msg.arbitration_id) or self._ext.get(msg.arbitration_id)  # type: ignore[attr-defined]
            return m.name if m is not None else _UNKNOWN
        except Exception:  # noqa: BLE001
            return _UNKNOWN
