"""CAN codec for the VCCS bus: DBC signals <-> ``can.Message`` with E2E protection.

One :class:`Codec` serves both sides of the bus (controller and plant emulator).  It loads the DBC
with cantools once, checks it, and compiles every message (:mod:`hil.codec.compile`): each signal into a
:class:`~hil.codec.framecode.Layout`, the message into generated ``encode`` and ``decode`` functions
(:mod:`hil.codec.framecode`) and, with E2E, the CRC look-up tables.  No cantools call on the hot path.
Decode never raises: it returns the values or counts the reason it rejects a frame
(:data:`REJECT_REASONS`, in the order they are checked).  The supported DBC subset (classical CAN,
integer signals with linear scaling, one byte order per message), the bit positions, the E2E
semantics and the thread rules: docs/codec.md.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping

import can
import cantools

from hil.codec.compile import FD_LENGTHS, CompiledMessage, compile_message
from hil.codec.e2e import frame_crc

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
_from_bytes = int.from_bytes  # bound once: ``int.from_bytes`` looks the classmethod up on every call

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

        self._by_name: dict[str, CompiledMessage] = {}
        self._std: dict[int, CompiledMessage] = {}
        self._ext: dict[int, CompiledMessage] = {}
        for cm in db.messages:
            m = compile_message(cm, e2e.get(cm.name), default_e2e=self._e2e_default,
                                max_counter_delta=self._max_counter_delta, dbc_path=self.dbc_path)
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

    # ------------------------------------------------------------- look-ups

    def _msg(self, name: str) -> CompiledMessage:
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

    def _counted(self, msg: can.Message) -> CompiledMessage:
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

    def encoder(self, name: str) -> Callable[[Mapping[str, float]], can.Message]:
        """:meth:`encode` of message ``name`` without its look-up, for a sender of one message every period
        (the daemon's command); KeyError naming the DBC file for an unknown message."""
        return self._msg(name).encode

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
