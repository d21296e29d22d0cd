"""Per-message frame code, generated as Python source from the message's compiled layout.

:class:`hil.codec.Codec` compiles each DBC message into a :class:`Layout` per signal and a
:class:`Frame` (ID, DLC, byte order, E2E); this module turns them into two plain Python functions
per message, once: ``encode(signals) -> can.Message`` (straight-line code for the common case,
anything unusual to :func:`pack_checked`, the loop that names the error) and
``decode(data) -> dict | str`` (the values, or why the payload is rejected).  Exactly the arithmetic
of the plain loops (:mod:`hil.codec.plain`), with only steps left out that cannot change a result;
why each may be left out, and how the frame is built: docs/codec.md, "The generated frame code".
"""
from __future__ import annotations

import functools
import hashlib
import linecache
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import can

from hil.codec.e2e import CRC8_POLY, CounterStatus, classify_counter

__all__ = ["Decoder", "Layout", "Frame", "Seal", "bit_limits", "make_encoder", "make_decoder", "pack_checked"]

#: Integers up to this magnitude are exact as floats.
_EXACT_FLOAT = 2**53

#: The decode rejection reasons (hil.codec.REJECT_REASONS) of a counter that is not OK.
_COUNTER_REASON = {CounterStatus.REPEATED: "counter_repeat", CounterStatus.SKIPPED: "counter_skip"}

#: The slots of ``can.Message`` and the value ``encode`` stores in each, in the order of ``can.Message.__init__``
#: (``{...}``: a field of the frame).
_MESSAGE_SLOTS = {
    "timestamp": "0.0", "arbitration_id": "{frame_id}", "is_extended_id": "{extended}", "is_remote_frame": "False",
    "is_error_frame": "False", "channel": "None", "is_fd": "{fd}", "is_rx": "False", "bitrate_switch": "{fd}",
    "error_state_indicator": "False", "data": "bytearray(value.to_bytes({dlc}, {byteorder!r}))", "dlc": "{dlc}",
}
#: The same frame by python-can's own constructor: what encode builds when the slots above are not python-can's
_MESSAGE_CALL = ("Message(arbitration_id={frame_id}, is_extended_id={extended}, dlc={dlc}, "
                 "data=bytearray(value.to_bytes({dlc}, {byteorder!r})), is_fd={fd}, bitrate_switch={fd}, is_rx=False)")


def _slots_match(message_class: type = can.Message) -> bool:
    """Whether ``message_class`` has exactly the slots encode fills (python-can 4's Message)."""
    return set(message_class.__slots__) - {"__weakref__"} == set(_MESSAGE_SLOTS)


#: Slot stores (half the cost of the keyword call) where python-can's Message has the expected slots; else
#: python-can's constructor, with a warning, rather than an AttributeError on a frame
FILL_SLOTS = _slots_match()
if not FILL_SLOTS:
    warnings.warn(f"hil.codec.framecode: python-can {can.__version__}'s Message has the slots "
                  f"{sorted(set(can.Message.__slots__) - {'__weakref__'})}, not {sorted(_MESSAGE_SLOTS)}: "
                  "frames are built with can.Message(...) (correct, about twice the cost)", RuntimeWarning,
                  stacklevel=2)


class Layout(NamedTuple):
    """One signal as the hot path sees it: raw bits in the frame's integer, scaling and limits."""

    name: str
    shift: int          # position of the signal's LSB in the frame's integer
    bits: int
    signed: bool
    scale: float        # int where scale and offset are both integers (as cantools)
    offset: float
    phys_lo: float      # DBC minimum (physical), or what the bits hold
    phys_hi: float
    raw_lo: int         # raw limits: the physical ones on the raw grid, inside what the bits hold
    raw_hi: int

    @property
    def mask(self) -> int:
        return (1 << self.bits) - 1

    @property
    def bit_limits(self) -> tuple[int, int]:
        return bit_limits(self.bits, self.signed)


class Seal(NamedTuple):
    """What the sender of an E2E message adds: the alive counter and the CRC, each where the profile has one."""

    counter_shift: int | None  # position of the counter in the frame's integer; None: no counter
    counter_mask: int | None   # modulus - 1 (the modulus is a power of two)
    crc_zero: int | None       # the frame CRC of an all-zero payload; None: no CRC
    crc_chunks: tuple[tuple[int, int, bytes], ...] | None  # hil.codec.e2e.frame_crc_chunks of the layout
    crc_shift: int | None      # position of the CRC byte in the frame's integer
    crc_byte: int = 0          # the payload byte that holds the CRC
    crc_poly: int = CRC8_POLY  # the CRC's algorithm (hil.codec.e2e.CRC8_ALGORITHMS), for the plain path
    data_id: int | None = None  # the CRC's Data ID (None: the arbitration ID), for the plain path

    @property
    def has_crc(self) -> bool:
        return self.crc_chunks is not None

    @property
    def has_counter(self) -> bool:
        return self.counter_mask is not None


class Frame(NamedTuple):
    """What a frame of the message carries besides its signals."""

    frame_id: int
    extended: bool
    dlc: int
    byteorder: str      # of the frame's integer: "little" (Intel) or "big" (Motorola)
    seal: Seal | None   # None: E2E off
    fd: bool = False    # a CAN FD frame (up to 64 bytes, sent with bit rate switch)


def bit_limits(bits: int, signed: bool) -> tuple[int, int]:
    """The smallest and the largest raw value ``bits`` bits hold (two's complement where ``signed``)."""
    if signed:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


def pack_checked(layouts: Mapping[str, Layout | None], signals: Mapping[str, float], message: str, dbc: str) -> int:
    """The frame's integer, signal by signal in the caller's order: the path that names what is wrong.

    ``layouts`` holds every signal of ``message``, None for one whose value
    is ignored (CRC and counter under E2E).  Raises ``ValueError`` for a name
    not in it (``dbc`` names the file) or a value outside the limits.  The
    generated ``encode`` does the same arithmetic where all is well.
    """
    value = 0
    for name, v in signals.items():
        try:
            s = layouts[name]
        except KeyError:
            raise ValueError(f"{message}: unknown signal {name!r} (not in {dbc})") from None
        if s is None or v is None:  # CRC/counter under E2E; None = not given
            continue
        if not s.phys_lo <= v <= s.phys_hi:
            raise ValueError(f"{message}.{name} = {v!r} is outside [{s.phys_lo}, {s.phys_hi}]")
        raw = round((v - s.offset) / s.scale)
        # Only reachable when a DBC limit is not on the scale grid.
        if raw < s.raw_lo:
            raw = s.raw_lo
        elif raw > s.raw_hi:
            raw = s.raw_hi
        value |= (raw & s.mask) << s.shift
    return value


class _Defer(Exception):
    """Raised inside the generated signal code where :func:`pack_checked` must decide."""


class _Source:
    """Lines of one generated function and the constants it needs."""

    def __init__(self, header: str) -> None:
        self.lines = [header]
        self.names: dict[str, Any] = {}

    def const(self, x: Any) -> str:
        if type(x) is int or (type(x) is float and math.isfinite(x)):
            return repr(x)
        name = f"_k{len(self.names)}"
        self.names[name] = x
        return name

    def add(self, indent: int, line: str) -> None:
        self.lines.append("    " * indent + line)

    def build(self, fn_name: str, where: str) -> Callable[..., Any]:
        """The function ``fn_name`` of the source; ``where`` names it in tracebacks (its file name, with a
        digest of the source: two DBCs' messages of one name differ)."""
        namespace = dict(self.names)
        source = "\n".join(self.lines) + "\n"
        exec(_compiled(source, f"<hil.codec.framecode {where} {hashlib.sha1(source.encode()).hexdigest()[:10]}>"),
             namespace)  # noqa: S102
        return namespace[fn_name]


@functools.lru_cache(maxsize=256)
def _compiled(source: str, filename: str) -> Any:
    """The code object of a generated source: each Codec of a DBC gets new functions, compiled once per process.
    The source is registered with :mod:`linecache` under ``filename``, so tracebacks, pdb and coverage show the
    generated lines (an entry without a modification time, which linecache.checkcache keeps)."""
    linecache.cache[filename] = (len(source), None, source.splitlines(keepends=True), filename)
    return compile(source, filename, "exec")


def _factory(args: str, signature: str, state: Sequence[tuple[str, str]]) -> _Source:
    """Source of ``make(args)`` that defines the function ``signature`` over the closure variables ``state``.

    ``state``: (name, initial value) of each per-message variable the function
    keeps between calls (an alive counter), none without E2E.  ``make`` is
    called once per Codec, so each Codec has its own state.
    """
    src = _Source(f"def make({args}):")
    for name, initial in state:
        src.add(1, f"{name} = {initial}")
    src.add(1, f"def {signature}:")
    if state:
        src.add(2, f"nonlocal {', '.join(name for name, _ in state)}")
    return src


def _field(shift: int, bits: int, frame_bits: int) -> str:
    """``(value >> shift) & mask``, without the parts that change nothing."""
    expr = f"(value >> {shift})" if shift else "value"
    return f"{expr} & {(1 << bits) - 1}" if shift + bits < frame_bits else expr


def _paren(expr: str) -> str:
    return expr if expr.isidentifier() else f"({expr})"


def _as_compared(x: float) -> float:
    """An int limit as the equal float (compares the same with any number, faster with a float)."""
    return float(x) if type(x) is int and abs(x) <= _EXACT_FLOAT else x


def _unscaled(s: Layout) -> bool:
    """Scale int 1 and offset int 0: ``raw * 1 + 0`` is ``raw``, an int."""
    return type(s.scale) is int and s.scale == 1 and type(s.offset) is int and s.offset == 0


def _adds_nothing(s: Layout) -> bool:
    """Whether ``raw * scale + offset == raw * scale``, of the same type and the same sign of zero, for any raw.

    An int product plus an int 0; a float product plus a zero, unless the
    product may be -0.0 (raw 0 times a negative scale: -0.0 + 0 is 0.0).
    """
    if s.offset != 0:
        return False
    if type(s.scale) is int:
        return type(s.offset) is int
    return type(s.scale) is float and s.scale > 0


def _is_flag(s: Layout) -> bool:
    """An unscaled unsigned bit with the limits [0, 1]."""
    return _unscaled(s) and s.bits == 1 and not s.signed and (s.phys_lo, s.phys_hi) == (0, 1)


def _exact_limits(s: Layout) -> bool:
    """Whether every int inside the physical limits is exact as a float."""
    return max(abs(s.phys_lo), abs(s.phys_hi)) <= _EXACT_FLOAT


def _divides_by_one(s: Layout) -> bool:
    """``round(v / 1) == round(v)`` for every value inside the limits: an unscaled signal with exact limits."""
    return _unscaled(s) and _exact_limits(s)


def _clamp_needed(s: Layout) -> bool:
    """Whether ``round((v - offset) / scale)`` of a value inside the limits may leave the raw limits.

    Subtracting a constant and dividing by a constant (correctly rounded
    operations, on ints or on floats) and round are monotonic, so the raw
    values of the two limits bound those of every value between them: an int
    value goes the int way, a float (or an int meeting a float) the float
    way, and each limit is computed here both ways, as the encoder does.
    Only a limit off the scale grid leaves the raw limits.
    """
    if not _exact_limits(s):
        return True
    ends = []
    for b in (s.phys_lo, s.phys_hi, float(s.phys_lo), float(s.phys_hi)):
        x = b if s.offset == 0 else b - s.offset
        ends.append(round(x) if _divides_by_one(s) else round(x / s.scale))
    return not all(s.raw_lo <= r <= s.raw_hi for r in ends)


def _pack_signal(src: _Source, indent: int, s: Layout) -> None:
    """The lines that OR one signal's raw value into ``value`` (``n``: how many of the dict's keys were used)."""
    # An unscaled signal mostly gets ints (flags, counters), a scaled one floats: compare like with like.
    lo, hi = (s.phys_lo, s.phys_hi) if _unscaled(s) else (_as_compared(s.phys_lo), _as_compared(s.phys_hi))
    src.add(indent, f"v = signals.get({s.name!r})")
    src.add(indent, "if v is None:")
    src.add(indent + 1, "n -= 1")
    src.add(indent, "else:")
    src.add(indent + 1, f"if not {src.const(lo)} <= v <= {src.const(hi)}:")
    src.add(indent + 2, "raise Defer")
    if _is_flag(s):  # round(v) of 0 <= v <= 1 is 1 exactly where v > 0.5 (half to even: round(0.5) == 0)
        src.add(indent + 1, "if v > 0.5:")
        src.add(indent + 2, f"value |= {1 << s.shift}")
        return
    x = "v" if s.offset == 0 else f"(v - {src.const(s.offset)})"
    src.add(indent + 1, f"raw = round({x})" if _divides_by_one(s) else f"raw = round({x} / {src.const(s.scale)})")
    if _clamp_needed(s):
        src.add(indent + 1, f"if raw < {s.raw_lo}:")
        src.add(indent + 2, f"raw = {s.raw_lo}")
        src.add(indent + 1, f"elif raw > {s.raw_hi}:")
        src.add(indent + 2, f"raw = {s.raw_hi}")
    raw = "raw" if s.raw_lo >= 0 else f"(raw & {s.mask})"
    src.add(indent + 1, f"value |= {raw} << {s.shift}" if s.shift else f"value |= {raw}")


def make_encoder(name: str, layouts: Mapping[str, Layout | None], frame: Frame,
                 dbc: str) -> Callable[[Mapping[str, float]], can.Message]:
    """``encode(signals)``: the ``can.Message`` of message ``name`` from physical values.

    ``layouts``: every signal, None for those whose value is ignored (CRC and
    counter under E2E; a dict naming them goes the checked way, which skips
    them).  Raises what :func:`pack_checked` raises.
    """
    given = [s for s in layouts.values() if s is not None]
    seal = frame.seal
    counted = seal is not None and seal.has_counter
    src = _factory(f"checked, Defer, new, Message, {_table_args(seal)}", "encode(signals)",
                   [("counter", "0")] if counted else [])
    src.add(2, "try:")
    src.add(3, "value = 0")
    src.add(3, f"n = {len(given)}  # signals given")
    for s in given:
        _pack_signal(src, 3, s)
    src.add(3, "fast = n == len(signals)")
    src.add(2, "except Exception:  # Defer, or a value that cannot be compared or rounded")
    src.add(3, "fast = False")
    src.add(2, "if not fast:")
    src.add(3, "value = checked(signals)")
    if counted:
        src.add(2, "c = counter")
        src.add(2, f"counter = (c + 1) & {seal.counter_mask}")
        src.add(2, f"value |= c << {seal.counter_shift}")
    if seal is not None and seal.has_crc:
        crc = _crc(seal, 8 * frame.dlc)
        src.add(2, f"value |= ({crc}) << {seal.crc_shift}" if seal.crc_shift else f"value |= {crc}")
    if FILL_SLOTS:
        src.add(2, "msg = new(Message)")
        for slot, expr in _MESSAGE_SLOTS.items():
            src.add(2, f"msg.{slot} = {expr.format(**frame._asdict())}")
    else:
        src.add(2, f"msg = {_MESSAGE_CALL.format(**frame._asdict())}")
    src.add(2, "return msg")
    src.add(1, "return encode")
    checked = functools.partial(pack_checked, layouts, message=name, dbc=dbc)
    encode = src.build("make", f"encode {name}")(checked, _Defer, can.Message.__new__, can.Message, *_tables(seal))
    encode.__qualname__ = f"Codec.encode.{name}"
    return encode


def _crc(seal: Seal, frame_bits: int) -> str:
    """The expression of the frame's CRC from ``value`` (whatever the CRC byte holds)."""
    look_ups = [f"t{k}[{_field(shift, mask.bit_length(), frame_bits)}]"
                for k, (shift, mask, _) in enumerate(seal.crc_chunks)]
    return " ^ ".join([str(seal.crc_zero), *look_ups])


def _tables(seal: Seal | None) -> list[bytes]:
    """The CRC's look-up tables, the arguments ``t0, t1, ...`` of a generated factory (none without a CRC)."""
    return [t for _, _, t in seal.crc_chunks] if seal is not None and seal.has_crc else []


def _table_args(seal: Seal | None) -> str:
    """``t0, t1, ...``: the factory's parameters for :func:`_tables` (a placeholder without a CRC)."""
    return ", ".join(f"t{k}" for k in range(len(_tables(seal)))) or "*_no_tables"


def _no_state() -> None:
    """The receive state of a message without E2E: none to forget, no counter to widen."""


#: ``(decode, reset, lost)`` of one message (see :func:`make_decoder`)
Decoder = tuple[Callable[[bytes | bytearray], dict[str, float] | str], Callable[[], None], Callable[[], None]]


def make_decoder(name: str, signals: Sequence[Layout], frame: Frame, max_delta: int) -> Decoder:
    """``(decode, reset, lost)`` of message ``name``: checks and values of a payload, a reset of its counter
    state, and the note of a frame of it rejected before its payload was read (a wrong DLC).

    ``decode(data)`` takes a payload of the DBC length (the codec has checked
    the frame type and DLC) and returns ``{signal: physical value}`` in DBC
    order, or the reason it rejects the payload, in this order: "crc" (E2E
    CRC, where the profile has one), "range" (a raw value outside its DBC limits), "counter_repeat" /
    "counter_skip" (E2E alive counter: a step of 1..``max_delta`` modulo the
    counter's modulus is OK, any other is named by
    :func:`hil.codec.e2e.classify_counter`, so the verdicts are those of
    :class:`hil.codec.e2e.CounterMonitor`; the state follows every counter that
    gets that far, so the next good frame after a repeat or a skip is OK).
    Each frame rejected before its counter was read ("crc", "range", or a
    ``lost()`` one) widens the next counter check by one, as AUTOSAR E2E's
    MaxDeltaCounter grows with every check cycle without valid data: the first
    good frame after k corrupt ones steps by k + 1 and is accepted, so one
    error costs one rejection, not two.  ``reset()``: the next counter is OK
    whatever it is.
    """
    seal, bits = frame.seal, 8 * frame.dlc
    counted = seal is not None and seal.has_counter
    src = _factory("from_bytes, classify, reasons, " + _table_args(seal), "decode(data)",
                   [("last", "None"), ("lost", "0")] if counted else [])
    src.add(2, f"value = from_bytes(data, {frame.byteorder!r})")
    if seal is not None and seal.has_crc:
        src.add(2, f"if data[{seal.crc_byte}] != {_crc(seal, bits)}:")
        if counted:
            src.add(3, "lost += 1")
        src.add(3, "return 'crc'")
    items = []
    for i, s in enumerate(signals):
        raw = _field(s.shift, s.bits, bits)
        bit_lo, bit_hi = s.bit_limits
        checks = [f"r{i} < {s.raw_lo}"] if s.raw_lo > bit_lo else []
        checks += [f"r{i} > {s.raw_hi}"] if s.raw_hi < bit_hi else []
        if s.signed or checks:
            src.add(2, f"r{i} = {raw}")
            if s.signed:
                src.add(2, f"if r{i} & {1 << (s.bits - 1)}:")
                src.add(3, f"r{i} -= {1 << s.bits}")
            if checks:
                src.add(2, f"if {' or '.join(checks)}:")
                if counted:
                    src.add(3, "lost += 1")
                src.add(3, "return 'range'")
            raw = f"r{i}"
        if _unscaled(s):
            phys = raw
        else:
            phys = f"{_paren(raw)} * {src.const(s.scale)}"
            if not _adds_nothing(s):
                phys = f"{phys} + {src.const(s.offset)}"
        items.append(f"{s.name!r}: {phys}")
    src.add(2, "out = {" + ", ".join(items) + "}")
    if counted:
        mask = seal.counter_mask
        src.add(2, f"counter = {_field(seal.counter_shift, mask.bit_length(), bits)}")
        src.add(2, "prev = last")
        src.add(2, "last = counter")
        src.add(2, f"allowed = {max_delta} + lost")
        src.add(2, "lost = 0")
        src.add(2, f"if prev is not None and not 0 < (counter - prev) & {mask} <= allowed:")
        src.add(3, f"return reasons[classify(counter, prev, allowed, {mask + 1})]")
    src.add(2, "return out")
    if counted:
        src.add(1, "def reset():")
        src.add(2, "nonlocal last, lost")
        src.add(2, "last = None")
        src.add(2, "lost = 0")
        src.add(1, "def note_lost():")
        src.add(2, "nonlocal lost")
        src.add(2, "lost += 1")
    src.add(1, "return decode, reset, note_lost" if counted else "return decode, None, None")
    decode, reset, lost = src.build("make", f"decode {name}")(int.from_bytes, classify_counter, _COUNTER_REASON,
                                                             *_tables(seal))
    decode.__qualname__ = f"Codec.decode.{name}"
    return (decode, reset, lost) if reset is not None else (decode, _no_state, _no_state)
