"""Codec figures: encode and decode of each hot message with E2E, beside plain cantools on the same frames.

What is compared (both sides end with the same thing in hand):

* encode: ``Codec.encode(name, signals)`` -> a ``can.Message`` with counter and
  CRC filled in; against ``db.encode_message(name, signals, strict=False)``
  with the counter set in the signals, the CRC computed with
  :func:`hil.codec.e2e.frame_crc` and written to byte 0, and the same
  ``can.Message(...)`` built from the bytes.
* decode: ``Codec.decode(msg)`` (frame type, DLC, CRC, range and alive counter
  checks) -> (name, signals); against a CRC check with
  :func:`hil.codec.e2e.frame_crc` plus ``db.decode_message(frame_id, data)``.  The
  plain side does no range or counter check: ours does more work.

Timing: batches of calls between two ``perf_counter_ns`` reads, the per-call
mean of each batch, the median over batches (the clock's own cost stays out).
"""
from __future__ import annotations

import functools
import gc
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools

from hil.codec import Codec
from hil.codec.e2e import AliveCounter, frame_crc

__all__ = ["BATCH", "HOT_MESSAGES", "SAMPLE_SIGNALS", "batch_medians_us", "codec_us"]

#: The messages of every control period (1 ms): the command out, the two sensor frames in.
HOT_MESSAGES = ("ValveCommand", "EncoderPosition", "CylinderPressures")

#: Physical values typical of a run (anything inside the DBC ranges would do).
SAMPLE_SIGNALS: dict[str, dict[str, float]] = {
    "ValveCommand": {"SpoolCommand": 1.234, "Enable": 1, "EncoderCounterEcho": 5},
    "EncoderPosition": {"Position": 0.123456, "PositionValid": 1, "Referenced": 1, "SensorError": 0},
    "CylinderPressures": {"P1": 29.595, "P2": 60.405, "P1Valid": 1, "P2Valid": 1, "PressureState": 0},
}

#: Frames per batch: a multiple of the 16 counter values, so a batch decoded again continues the counter.
BATCH = 256


def batch_medians_us(cases: list[tuple[Callable[[Any], object], list[Any]]], batches: int) -> list[float]:
    """Per ``(fn, args)`` case: the median over ``batches`` of the mean time of one ``fn(arg)`` call, in us.

    The cases take turns batch by batch, so a load change on a shared machine
    hits all of them alike and their ratio stays fair.
    """
    clock = time.perf_counter_ns
    means: list[list[float]] = [[] for _ in cases]
    for _ in range(batches):
        for (fn, args), out in zip(cases, means):
            t0 = clock()
            for a in args:
                fn(a)
            out.append((clock() - t0) / len(args) / 1e3)
    return [statistics.median(m) for m in means]


def _plain_encoder(db: cantools.database.Database, name: str) -> Callable[[dict], can.Message]:
    cm = db.get_message_by_name(name)
    frame_id, ext, dlc = cm.frame_id, bool(cm.is_extended_frame), cm.length
    counter = AliveCounter(modulus=1 << cm.get_signal_by_name("Counter").length)
    encode = db.encode_message

    def encode_plain(signals: dict) -> can.Message:
        signals["Counter"] = counter.next()
        data = bytearray(encode(name, signals, strict=False))
        data[0] = frame_crc(frame_id, data, extended=ext)
        return can.Message(arbitration_id=frame_id, is_extended_id=ext, dlc=dlc, data=data, is_fd=False,
                           is_rx=False)
    return encode_plain


def _plain_decoder(db: cantools.database.Database) -> Callable[[can.Message], dict | None]:
    decode = db.decode_message

    def decode_plain(msg: can.Message) -> dict | None:
        data = msg.data
        if frame_crc(msg.arbitration_id, data, extended=msg.is_extended_id) != data[0]:
            return None
        return decode(msg.arbitration_id, data)
    return decode_plain


def codec_us(dbc_path: str | Path, *, batches: int = 200,
             progress: Callable[[float], None] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    """Per hot message: encode and decode medians in us, ours (``hil``) and plain ``cantools``, and hil/cantools."""
    db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
    out: dict[str, dict[str, dict[str, float]]] = {}
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()  # a collection inside one side's batches would bias the ratio
    try:
        for n, name in enumerate(HOT_MESSAGES):
            signals = SAMPLE_SIGNALS[name]
            sender, receiver = Codec(dbc_path), Codec(dbc_path)
            frames = [sender.encode(name, signals) for _ in range(BATCH)]   # counters 0..15, 16 times
            bad = sum(receiver.decode(f) is None for f in frames)
            if bad:
                raise RuntimeError(f"bench: {bad} of {BATCH} {name} frames rejected by the codec: {receiver.rejected}")
            plain_in = {**signals, "Crc": 0, "Counter": 0}
            encode_plain, decode_plain = _plain_encoder(db, name), _plain_decoder(db)
            if decode_plain(encode_plain(dict(plain_in))) is None:
                raise RuntimeError(f"bench: the plain cantools path failed its own CRC on {name}")
            ours_enc, plain_enc, ours_dec, plain_dec = batch_medians_us([
                (functools.partial(sender.encode, name), [signals] * BATCH),
                (encode_plain, [plain_in] * BATCH),
                (receiver.decode, frames),
                (decode_plain, frames),
            ], batches)
            if receiver.rejected:
                raise RuntimeError(f"bench: the codec rejected {name} frames while timed: {receiver.rejected}")
            out[name] = {
                "encode": {"hil": ours_enc, "cantools": plain_enc, "ratio": ours_enc / plain_enc},
                "decode": {"hil": ours_dec, "cantools": plain_dec, "ratio": ours_dec / plain_dec},
            }
            if progress:
                progress((n + 1) / len(HOT_MESSAGES))
    finally:
        if gc_was_enabled:
            gc.enable()
    return out
