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
"""
from __future__ import annotations

import math
from pathlib import Path

import cantools

__all__ = ["BITRATES", "CITATION", "FORMULA", "bus_load", "cyclic_frames", "frame_bits"]

#: Bitrates of the figure (classical CAN).
BITRATES = (500_000, 1_000_000)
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


def cyclic_frames(dbc_path: str | Path) -> list[dict]:
    """The DBC's messages with a cycle time: name, ID, DLC, cycle time and worst-case / nominal bits."""
    db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
    out = []
    for m in db.messages:
        if not m.cycle_time:
            continue
        ext = bool(m.is_extended_frame)
        out.append({"name": m.name, "id": m.frame_id, "extended": ext, "dlc": m.length, "cycle_ms": m.cycle_time,
                    "bits": frame_bits(m.length, extended=ext),
                    "bits_unstuffed": frame_bits(m.length, extended=ext, stuffing=False)})
    return out


def bus_load(frames: list[dict], *, loop_period_ms: float = 1.0, bitrates=BITRATES,
             max_load: float = 1.0) -> dict:
    """Load in percent at each bitrate at the configured loop rate, and the highest loop rate the frames allow.

    A frame whose cycle time equals ``loop_period_ms`` is sent once per control
    cycle and scales with the loop rate; the others keep their cycle time.
    """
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
