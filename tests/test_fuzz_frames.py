"""Decoder fuzzing at volume: 1e5 frames per run, built from hypothesis-drawn recipes.

Each example draws a recipe (a message of ours or a foreign ID, a mutation mix, a seed);
the seed expands it into a burst of 100 frames: valid frames of the message, bit flips,
truncations and extensions, random payloads, foreign IDs, and the frame-type flags.
No exception may escape the decode path, every frame is accepted or counted under one
reason, and an accepted frame carries values inside its DBC ranges.
"""
from __future__ import annotations

import random

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.codec import REJECT_REASONS, Codec
from hil.process_config import load_daemon_config

CFG = load_daemon_config()
SENDER = Codec(CFG.dbc_path)
NAMES = sorted(SENDER.names)
BURST = 100
EXAMPLES = 1000  # hypothesis runs all of them (no failure, a large space): x BURST = 1e5 frames per run


def _valid(name: str, rng: random.Random) -> can.Message:
    cm = SENDER.message(name)
    signals = {}
    for s in cm.signals:
        if s.name in ("Crc", "Counter"):
            continue
        lo, hi = s.minimum, s.maximum
        signals[s.name] = round(rng.uniform(lo, hi) / s.scale) * s.scale if s.scale != 1 else rng.randint(int(lo), int(hi))
        signals[s.name] = min(max(signals[s.name], lo), hi)
    return SENDER.encode(name, signals)


def _mutate(msg: can.Message, kind: str, rng: random.Random) -> can.Message:
    data = bytearray(msg.data)
    if kind == "flip":
        i = rng.randrange(len(data) * 8)
        data[i // 8] ^= 1 << (i % 8)
    elif kind == "truncate":
        data = data[:rng.randrange(len(data))]
    elif kind == "extend":
        data = data + bytes([rng.randrange(256)])
    elif kind == "random":
        data = bytearray(rng.randbytes(rng.randint(0, 8)))
    arb = msg.arbitration_id
    ext = False
    if kind == "foreign":
        arb = rng.randrange(0x800)
    elif kind == "extended":
        arb, ext = rng.randrange(0x20000000), True
    flags = {"is_error_frame": kind == "error", "is_remote_frame": kind == "remote", "is_fd": kind == "fd"}
    return can.Message(arbitration_id=arb, is_extended_id=ext, data=bytes(data) if kind != "remote" else None,
                       dlc=len(data) if kind != "remote" else msg.dlc, check=False, **flags)


KINDS = ("valid", "flip", "truncate", "extend", "random", "foreign", "extended", "error", "remote", "fd")


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)
@given(name=st.sampled_from(NAMES), weights=st.lists(st.integers(0, 5), min_size=len(KINDS), max_size=len(KINDS)),
       seed=st.integers(0, 2 ** 32 - 1), reset=st.booleans())
def test_bursts_of_mutated_frames_are_accepted_or_counted(name, weights, seed, reset):
    rng = random.Random(seed)
    receiver = Codec(CFG.dbc_path)
    if not any(weights):
        weights = [1] * len(KINDS)
    kinds = rng.choices(KINDS, weights=weights, k=BURST)
    accepted = 0
    for kind in kinds:
        msg = _valid(name, rng)
        if kind != "valid":
            msg = _mutate(msg, kind, rng)
        if reset and rng.random() < 0.1:
            receiver.reset_counters()
        result = receiver.decode(msg)  # must never raise
        if result is not None:
            accepted += 1
            got, values = result
            cm = SENDER.message(got)
            assert cm.frame_id == msg.arbitration_id and not msg.is_extended_id
            for s in cm.signals:
                assert s.minimum - 1e-9 <= values[s.name] <= s.maximum + 1e-9
    assert accepted == sum(receiver.accepted.values())
    assert accepted + receiver.rejected_total() == BURST
    assert {reason for _, reason in receiver.rejected} <= set(REJECT_REASONS)
    assert ("unknown", "internal") not in receiver.rejected and not any(r == "internal" for _, r in receiver.rejected)

