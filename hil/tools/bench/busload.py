"""Bus load of the configured cyclic frames on classical CAN, computed from the DBC (no measurement).

Worst-case length of a classical CAN data frame with ``n`` data bytes, in bits,
including bit stuffing at its worst and the 3-bit interframe space
(Davis, Burns, Bril, Lukkien 2007, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", Real-Time Systems
35(3), eq. (1))::

    bits(n) = g + 8n + 13 + floor((g + 8n - 1) / 4)

with ``g = 34`` for an 11-bit identifier and ``g = 54`` for a 29-bit one: the
``g + 8n`` bits from start of frame to the CRC are the ones subject to
stuffing (at worst one stuff bit per 4 after the first), the 13 are CRC
delimiter, ACK slot and delimiter, end of frame (7) and interframe space (3).
For an 11-bit DLC 8 frame: 34 + 64 + 13 + 24 = 135 bits (111 without stuffing).

Load at bitrate ``B`` is ``sum(bits_i / T_i) / B`` over the cyclic frames
(``GenMsgCycleTime`` of the DBC).  The frames whose cycle time is the control
period scale with the loop rate; the others (10 ms status frames) stay, so the
highest loop rate at a bitrate is ``(B * max_load - fixed) / per_cycle_bits``.

A CAN FD frame (ISO 11898-1:2015) runs its arbitration and its ACK to IFS at
the nominal bit rate and, with bit rate switch, the rest at the data bit rate;
its length at worst, in the two phases (:func:`fd_frame_bits`)::

    nominal = a + floor((a - 1) / 4) + 12            a = 17 (11-bit ID) or 36 (29-bit ID)
    data    = 5 + 8n + s + 4 + c + f + 1             c = 17 (n <= 16) or 21, f = 1 + (4 + c) // 4

with ``s`` the dynamic stuff bits of ESI, DLC and data (at worst one per 4 bits
of the whole dynamically stuffed part, less those of the arbitration), the
4-bit stuff count, the CRC ``c`` with its fixed stuff bits ``f`` and the CRC
delimiter.  A 16-byte frame: 33 + 194 bits, 130 us at 1 / 2 Mbit/s, against
two classical 8-byte frames' 270 us at 1 Mbit/s.  The load is then time on
the wire per second: ``sum((nominal / B + data / D) / T)``.
"""
from __future__ import annotations

import math
from pathlib import Path

import cantools

from hil.codec.codec import FD_LENGTHS

__all__ = ["BITRATES", "CITATION", "FD_BITRATES", "FORMULA", "bus_load", "cyclic_frames", "fd_frame_bits",
           "frame_bits"]

#: Bitrates of the figure (classical CAN).
BITRATES = (500_000, 1_000_000)
#: (nominal, data) bit rates of the figure for a DBC with CAN FD messages
FD_BITRATES = ((500_000, 2_000_000), (1_000_000, 2_000_000), (1_000_000, 5_000_000))
FD_SOURCE = "ISO 11898-1:2015 CAN FD frame format (arbitration and ACK..IFS at the nominal rate, the rest at the data rate)"
FD_FORMULA = ("nominal = a + floor((a - 1)/4) + 12, data = 5 + 8n + s + 4 + c + f + 1 (a = 17 or 36, c = 17 or 21 "
              "CRC bits, f their fixed stuff bits, s the dynamic stuff bits of the data phase)")
CITATION = ("Davis, Burns, Bril, Lukkien (2007), Controller Area Network (CAN) schedulability analysis: "
            "refuted, revisited and revised, Real-Time Systems 35(3):239-272, eq. (1)")
FORMULA = "bits = g + 8n + 13 + floor((g + 8n - 1)/4), g = 34 (11-bit ID) or 54 (29-bit ID); 3-bit IFS included"


def frame_bits(n_bytes: int, *, extended: bool = False, stuffing: bool = True) -> int:
    """Bits on the wire of one classical CAN data frame with ``n_bytes`` (0..8) data bytes, IFS included."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classical CAN carries 0..8 data bytes, got {n_bytes}")
    g = 54 if extended else 34
    stuffed = (g + 8 * n_bytes - 1) // 4 if stuffing else 0
    return g + 8 * n_bytes + 13 + stuffed


def fd_frame_bits(n_bytes: int, *, extended: bool = False) -> tuple[int, int]:
    """Bits on the wire of one CAN FD data frame with bit rate switch at worst: (at the nominal rate, at the data
    rate), IFS included (see the module doc)."""
    if n_bytes not in FD_LENGTHS:
        raise ValueError(f"CAN FD carries {', '.join(map(str, FD_LENGTHS))} data bytes, got {n_bytes}")
    a = 36 if extended else 17
    arb_stuff = (a - 1) // 4
    data_stuff = (a + 5 + 8 * n_bytes - 1) // 4 - arb_stuff
    crc = 17 if n_bytes <= 16 else 21
    return a + arb_stuff + 12, 5 + 8 * n_bytes + data_stuff + 4 + crc + 1 + (4 + crc) // 4 + 1


def cyclic_frames(dbc_path: str | Path) -> list[dict]:
    """The DBC's messages with a cycle time: name, ID, DLC, cycle time and worst-case / nominal bits."""
    db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
    out = []
    for m in db.messages:
        if not m.cycle_time:
            continue
        ext = bool(m.is_extended_frame)
        if m.is_fd:
            nominal, data = fd_frame_bits(m.length, extended=ext)
            out.append({"name": m.name, "id": m.frame_id, "extended": ext, "dlc": m.length, "cycle_ms": m.cycle_time,
                        "fd": True, "bits": nominal, "data_bits": data})
            continue
        out.append({"name": m.name, "id": m.frame_id, "extended": ext, "dlc": m.length, "cycle_ms": m.cycle_time,
                    "bits": frame_bits(m.length, extended=ext),
                    "bits_unstuffed": frame_bits(m.length, extended=ext, stuffing=False)})
    return out


def _fd_load(frames: list[dict], loop_period_ms: float, max_load: float, fd_bitrates) -> dict:
    """The load of frames some of which are CAN FD: time on the wire per second at each (nominal, data) pair."""
    out: dict = {}
    for nominal, data in fd_bitrates:
        def wire_s(f: dict) -> float:
            return f["bits"] / nominal + f.get("data_bits", 0) / data
        per_cycle_s = sum(wire_s(f) for f in frames if math.isclose(f["cycle_ms"], loop_period_ms))
        fixed = sum(wire_s(f) * 1000.0 / f["cycle_ms"] for f in frames if not math.isclose(f["cycle_ms"], loop_period_ms))
        busy = per_cycle_s * 1000.0 / loop_period_ms + fixed
        out[f"{nominal}/{data}"] = {"load_pct": 100.0 * busy,
                                    "max_loop_rate_Hz": (max_load - fixed) / per_cycle_s if per_cycle_s else math.inf}
    return out


def bus_load(frames: list[dict], *, loop_period_ms: float = 1.0, bitrates=BITRATES, fd_bitrates=FD_BITRATES,
             max_load: float = 1.0) -> dict:
    """Load in percent at each bitrate at the configured loop rate, and the highest loop rate the frames allow.

    A frame whose cycle time equals ``loop_period_ms`` is sent once per control
    cycle and scales with the loop rate; the others keep their cycle time.
    """
    if any(f.get("fd") for f in frames):
        return {"formula": f"{FORMULA}; CAN FD frames: {FD_FORMULA}", "loop_rate_Hz": 1000.0 / loop_period_ms,
                "frames": frames, "max_load": max_load, **_fd_load(frames, loop_period_ms, max_load, fd_bitrates),
                "source": f"{CITATION}; {FD_SOURCE}"}
    per_cycle = sum(f["bits"] for f in frames if math.isclose(f["cycle_ms"], loop_period_ms))
    fixed_bps = sum(f["bits"] * 1000.0 / f["cycle_ms"] for f in frames
                    if not math.isclose(f["cycle_ms"], loop_period_ms))
    nominal_bps = sum(f["bits_unstuffed"] * 1000.0 / f["cycle_ms"] for f in frames)
    loop_hz = 1000.0 / loop_period_ms
    worst_bps = per_cycle * loop_hz + fixed_bps
    out: dict = {"formula": FORMULA, "source": CITATION, "loop_rate_Hz": loop_hz, "frames": frames,
                 "bits_per_cycle": per_cycle, "fixed_bits_per_s": fixed_bps, "bits_per_s": worst_bps,
                 "bits_per_s_unstuffed": nominal_bps, "max_load": max_load}
    for rate in bitrates:
        out[str(rate)] = {
            "load_pct": 100.0 * worst_bps / rate,
            "load_pct_unstuffed": 100.0 * nominal_bps / rate,
            "max_loop_rate_Hz": (rate * max_load - fixed_bps) / per_cycle if per_cycle else math.inf,
        }
    return out
