"""hil.codec.framecode: the generated per-message encode/decode functions against the plain loops they stand for.

The reference for decode's values is the loop the codec ran before the generated code
(shift, mask, sign extension, range check, ``raw * scale + offset`` per
signal), for encode's signal part :func:`hil.codec.framecode.pack_checked` (the loop
that also names the errors).  Both sides get the same layouts - those the codec compiles
from three DBCs, and random ones - so what is compared is exactly the
generated code: values, types and the sign of zero.  The layouts themselves
are cross-checked with cantools in tests/test_codec*.py.
"""
from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.codec import Codec
from hil.codec.framecode import Frame, Layout, bit_limits, make_decoder, make_encoder, pack_checked
from tests.dbcs import E2E_INTEL, PREAMBLE

ROOT = Path(__file__).resolve().parents[1]

#: Every rule of the generator on one side or the other: negative scales, offsets, an int scale
#: other than 1, a limit off the scale grid, a float offset beside an unscaled step, signed bits.
ODD_DBC = PREAMBLE + "BO_ 256 Odd: 8 A\n" + E2E_INTEL + """ SG_ Neg : 12|4@1- (-0.5,0) [-4|3.5] "-" B
 SG_ Off : 16|8@1+ (0.1,-5) [-5|20.5] "-" B
 SG_ Two : 24|8@1- (2,1) [-255|255] "-" B
 SG_ Grid : 32|8@1- (0.5,0) [-3.9|3.9] "-" B
 SG_ Half : 40|8@1+ (1,0.5) [0.5|255.5] "-" B
 SG_ Flag : 48|1@1+ (1,0) [0|1] "-" B
 SG_ SFlag : 49|1@1- (1,0) [-1|0] "-" B
 SG_ Wide : 50|14@1+ (1,0) [0|16383] "-" B
BO_ 2566852641 Moto: 7 A
 SG_ A : 7|12@0- (0.25,-3) [-515|508.75] "-" B
 SG_ B : 11|4@0+ (1,0) [0|15] "-" B
 SG_ C : 23|32@0+ (0.001,0) [0|4294967.295] "-" B
 SG_ D : 55|8@0- (-1,0) [-127|128] "-" B
"""


def _odd_dbc(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("odd") / "odd.dbc"
    path.write_text(ODD_DBC)
    return path


@pytest.fixture(scope="module")
def codecs(tmp_path_factory) -> list[Codec]:
    return [Codec(ROOT / "dbc" / "vccs.dbc"), Codec(ROOT / "dbc" / "rig_example.dbc"), Codec(_odd_dbc(tmp_path_factory))]


# ---------------------------------------------------------------- references


def reference_decode(layouts: list[Layout], value: int) -> dict | None:
    """The codec's decode loop before the generated code; None: out of range."""
    out = {}
    for s in layouts:
        raw = (value >> s.shift) & s.mask
        if s.signed and raw & (1 << (s.bits - 1)):
            raw -= 1 << s.bits
        if raw < s.raw_lo or raw > s.raw_hi:
            return None
        out[s.name] = raw * s.scale + s.offset
    return out


def same_number(a: object, b: object) -> bool:
    """Equal, of the same type, and (floats) with the same sign of zero."""
    if type(a) is not type(b) or a != b:
        return False
    return not isinstance(a, float) or math.copysign(1.0, a) == math.copysign(1.0, b)


def assert_same_values(got: dict | str, want: dict | None) -> None:
    """decode's result is the reference's: the same values (type, sign of zero), or "range" where it had none."""
    if want is None:
        assert got == "range"
        return
    assert type(got) is dict and list(got) == list(want)
    for k in want:
        assert same_number(got[k], want[k]), (k, got[k], want[k])


def _outcome(fn, *args) -> tuple[str, object]:
    try:
        return "value", fn(*args)
    except Exception as exc:  # noqa: BLE001 - compared, not swallowed
        return "raised", (type(exc), str(exc))


@functools.cache
def _values_for(s: Layout) -> st.SearchStrategy:
    """Numbers a caller may give for ``s``: in range (grid points, ties, limits), out of range, odd types."""
    grid = st.integers(s.raw_lo, s.raw_hi)
    inside = st.one_of(
        st.floats(s.phys_lo, s.phys_hi, allow_nan=False),
        grid.map(lambda r: r * s.scale + s.offset),
        grid.map(lambda r: (r + 0.5) * s.scale + s.offset),  # rounding ties: half to even
        st.sampled_from([s.phys_lo, s.phys_hi, float(s.phys_lo), float(s.phys_hi)]),
        st.integers(math.ceil(s.phys_lo), math.floor(s.phys_hi)) if s.phys_hi - s.phys_lo >= 1 else st.nothing(),
    )
    odd = st.one_of(
        st.just(None), st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.booleans(),
        st.floats(s.phys_hi, s.phys_hi + 10, exclude_min=True), st.floats(s.phys_lo - 10, s.phys_lo, exclude_max=True),
        inside.map(np.float64), st.just("1"),
    )
    return st.one_of(inside, inside, inside, odd)


@st.composite
def signal_dicts(draw, layouts: dict[str, Layout | None]) -> dict:
    keys = draw(st.lists(st.sampled_from([*layouts, "NoSuchSignal"]), unique=True))
    d = {}
    for k in keys:
        s = layouts.get(k)
        d[k] = draw(_values_for(s)) if s is not None else draw(st.one_of(st.integers(0, 15), st.none()))
    return d


def _clean(layouts: dict[str, Layout | None], d: dict) -> bool:
    """Every key a packable signal, every value a number inside its limits: the case encode must take itself."""
    return all(layouts.get(k) is not None and v is not None and type(v) is not str
               and layouts[k].phys_lo <= v <= layouts[k].phys_hi for k, v in d.items())


class _NoItems(dict):
    """A dict whose items() fails: only the checked loop iterates the items, the generated code does not."""

    def items(self):
        raise AssertionError("the checked loop ran for a dict the generated code must take")


def assert_encode_agrees(encode, layouts: dict[str, Layout | None], byteorder: str, d: dict, where: tuple[str, str]):
    """encode's signal bits are pack_checked's integer, or it raises what pack_checked raises (``where``: message, DBC)."""
    checked = _outcome(pack_checked, layouts, d, *where)
    got = _outcome(encode, _NoItems(d) if _clean(layouts, d) else d)
    if checked[0] == "raised":
        assert got == checked, d
        return
    assert got[0] == "value", (d, got)
    signal_bits = 0
    for s in layouts.values():
        if s is not None:
            signal_bits |= s.mask << s.shift
    assert int.from_bytes(got[1].data, byteorder) & signal_bits == checked[1], d


# -------------------------------------------------------- the codec's layouts


_PLAIN: dict[str, Codec] = {}


def _plain(codec: Codec) -> Codec:
    """A codec of the same DBC with E2E off: decode returns every signal's value, CRC and counter unchecked."""
    plain = _PLAIN.get(codec.dbc_path)
    if plain is None:
        plain = _PLAIN[codec.dbc_path] = Codec(codec.dbc_path, e2e=dict.fromkeys(codec.names, False))
    return plain


def _draw_message(data: st.DataObject, codecs: list[Codec]) -> tuple[Codec, str, object]:
    """A codec, one of its message names and the codec's compiled message."""
    codec = data.draw(st.sampled_from(codecs))
    name = data.draw(st.sampled_from(codec.names))
    return codec, name, codec._msg(name)


@settings(max_examples=400, deadline=None)
@given(data=st.data())
def test_decode_values_match_the_reference_loop(codecs, data):
    codec, name, _ = _draw_message(data, codecs)
    m = _plain(codec)._msg(name)
    value = data.draw(st.integers(0, (1 << (8 * m.dlc)) - 1))
    got = m.decode(value.to_bytes(m.dlc, m.byteorder))
    assert_same_values(got, reference_decode(list(m.tx_signals.values()), value))


def test_decode_keeps_plus_zero_of_a_negative_scale(codecs):
    """raw 0 of a negative scale: 0 * -0.5 = -0.0, + 0 = 0.0 - the generated code keeps the + 0."""
    out = _plain(codecs[2])._msg("Odd").decode(bytes(8))
    assert out["Neg"] == 0 and math.copysign(1.0, out["Neg"]) == 1.0


@settings(max_examples=1000, deadline=None)
@given(data=st.data())
def test_encode_is_the_checked_loop_or_defers_to_it(codecs, data):
    codec, name, m = _draw_message(data, codecs)
    d = data.draw(signal_dicts(m.tx_signals))
    assert_encode_agrees(m.encode, m.tx_signals, m.byteorder, d, (name, codec.dbc_path))


def test_encode_defers_what_it_does_not_handle(codecs):
    vccs = codecs[0]
    clean = {"Position": 0.1, "PositionValid": 1}
    assert vccs.encode("EncoderPosition", _NoItems(clean)).data[2:5] == (100000).to_bytes(3, "little")
    for d in ({"Position": 0.1, "Counter": 3}, {"Position": None}, {"Position": 0.6}, {"Position": math.nan},
              {"Positon": 0.1}, {"Position": "0.1"}):
        with pytest.raises(AssertionError, match="checked loop ran"):
            vccs.encode("EncoderPosition", _NoItems(d))
    assert vccs.encode("EncoderPosition", {"Position": 0.1, "Counter": 3}).data[2:5] == (100000).to_bytes(3, "little")
    with pytest.raises(ValueError, match="Positon"):
        vccs.encode("EncoderPosition", {"Positon": 0.1})
    with pytest.raises(ValueError, match=r"EncoderPosition.Position = 0.6 is outside \[-0.5, 0.5\]") as info:
        vccs.encode("EncoderPosition", {"Position": 0.6})
    assert info.value.__context__ is None  # no "during handling of _Defer" in the traceback
    with pytest.raises(TypeError, match="not supported between instances of 'float' and 'str'"):
        vccs.encode("EncoderPosition", {"Position": "0.1"})


# ----------------------------------------------------------- random layouts


_SCALES = st.one_of(st.sampled_from([1, 2, -1, 3, 1.0, -1.0, 0.5, -0.5, 1e-6, 0.005]),
                    st.floats(1e-4, 100).flatmap(lambda x: st.sampled_from([x, -x])))
_OFFSETS = st.one_of(st.sampled_from([0, 0.0, -0.0, 1, -3, 0.5, -1e-3]), st.floats(-1e3, 1e3))


@st.composite
def layouts(draw, name: str, shift: int) -> Layout:
    """A signal at ``shift``: any width, sign, scale and offset type, raw and physical limits anywhere inside."""
    bits = draw(st.integers(1, min(24, 64 - shift)))
    signed = draw(st.booleans())
    lo, hi = bit_limits(bits, signed)
    raw_lo, raw_hi = sorted(draw(st.lists(st.integers(lo, hi), min_size=2, max_size=2)))
    scale, offset = draw(_SCALES), draw(_OFFSETS)
    ends = sorted((raw_lo * scale + offset, raw_hi * scale + offset))
    slack = draw(st.sampled_from([0, 0, abs(scale) / 3]))  # limits on the grid, or off it
    phys_lo, phys_hi = ends[0] - slack, ends[1] + slack
    if draw(st.booleans()) and float(phys_lo).is_integer() and float(phys_hi).is_integer():
        phys_lo, phys_hi = int(phys_lo), int(phys_hi)  # int limits, as cantools gives for unscaled signals
    return Layout(name, shift, bits, signed, scale, offset, phys_lo, phys_hi, raw_lo, raw_hi)


@st.composite
def messages(draw) -> list[Layout]:
    out, shift = [], 0
    while shift < 64 and len(out) < 5:
        s = draw(layouts(f"S{len(out)}", shift))
        out.append(s)
        shift += s.bits + draw(st.integers(0, 3))
    return out


@settings(max_examples=300, deadline=None)
@given(messages(), st.sampled_from(["little", "big"]), st.data())
def test_random_layouts_encode_and_decode_as_the_loops(sigs, byteorder, data):
    by_name, frame = {s.name: s for s in sigs}, Frame(0x100, False, 8, byteorder, None)
    decode, _, _ = make_decoder("T", sigs, frame, max_delta=1)
    encode = make_encoder("T", by_name, frame, "x.dbc")
    for _ in range(5):
        value = data.draw(st.integers(0, 2**64 - 1))
        assert_same_values(decode(value.to_bytes(8, byteorder)), reference_decode(sigs, value))
    for _ in range(5):
        assert_encode_agrees(encode, by_name, byteorder, data.draw(signal_dicts(by_name)), ("T", "x.dbc"))


def test_a_traceback_shows_the_generated_line():
    """The generated source is in linecache: a traceback through encode shows the line that ran."""
    import traceback

    codec = Codec(ROOT / "dbc/vccs.dbc")
    with pytest.raises(TypeError) as err:
        codec.encode("ValveCommand", {"SpoolCommand": "not a number", "Enable": 1, "EncoderCounterEcho": 0})
    frames = [f for f in traceback.extract_tb(err.value.__traceback__) if f.filename.startswith("<hil.codec.framecode")]
    assert frames and frames[0].filename.startswith("<hil.codec.framecode encode ValveCommand ")
    assert frames[0].line == "value = checked(signals)"


def test_a_python_can_with_other_message_slots_gets_its_constructor_and_a_warning():
    """No ImportError if python-can's Message ever changes its slots: a warning, and frames from can.Message(...)
    equal to those the slot stores build (a subprocess: the check runs at import)."""
    import subprocess
    import sys

    probe = """
import warnings, can
class Message(can.Message):
    __slots__ = ("extra",)
can.Message = Message
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    from hil.codec import framecode, Codec
assert not framecode.FILL_SLOTS
assert any("frames are built with can.Message" in str(w.message) for w in caught), [str(w.message) for w in caught]
msg = Codec("dbc/vccs.dbc").encode("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1, "EncoderCounterEcho": 3})
assert type(msg) is Message
print(msg.arbitration_id, msg.is_extended_id, msg.dlc, bytes(msg.data).hex(), msg.is_fd, msg.is_rx, msg.timestamp)
"""
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    ours = Codec(ROOT / "dbc/vccs.dbc").encode("ValveCommand", {"SpoolCommand": 1.5, "Enable": 1, "EncoderCounterEcho": 3})
    assert out.stdout.split() == [str(ours.arbitration_id), str(ours.is_extended_id), str(ours.dlc),
                                  bytes(ours.data).hex(), str(ours.is_fd), str(ours.is_rx), str(ours.timestamp)]
