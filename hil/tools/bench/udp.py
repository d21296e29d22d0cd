"""Transport figures: python-can's udp_multicast against hil_udp_multicast, per frame, in one run.

What is measured (the same frame, a classic 8-byte standard data frame, on
both; each receiving bus has a filter for exactly its ID, as the daemon's):

* ``recv``: ``bus.recv(timeout)`` with the frame already waiting in the
  socket (a raw socket sends one datagram to the group before each call,
  outside the timing): readiness wait, ``recvmsg``, decode, filters;
* ``send``: ``bus.send(msg)``: pack and ``sendto``, which on loopback
  delivers to every member socket within the call: measured with the two
  sending buses alone on the group, as a daemon and an emulator are;
* ``unpack`` / ``pack``: the decode and encode of the datagram alone, in process.

Timing: one ``perf_counter_ns`` pair around each call, the median over all
calls; the cases take turns in batches of 100 calls (hot caches, as in a busy
loop), so a load change on a shared machine hits all of them alike.  IP multicast: the command re-executes itself
in a private network namespace (network rule).

    python -m hil.tools.bench.udp                  # 20000 calls each, a table
    python -m hil.tools.bench.udp --calls 50000 --json
"""
from __future__ import annotations

import argparse
import functools
import socket
import statistics
import sys
import time
from collections.abc import Callable

import can
from can.interfaces.udp_multicast import UdpMulticastBus as StockBus
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from hil import jsonout
from hil.transport.udp_multicast import wire as udp_wire
from hil.transport.netns import reexec_in_private_netns
from hil.transport.udp_multicast.bus import INTERFACE, UdpMulticastBus

__all__ = ["BATCH", "FRAME", "GROUP", "OTHER", "PORT", "WANTED", "main", "transport_us"]

GROUP, PORT = "239.74.163.99", 43113
FRAME = can.Message(arbitration_id=0x110, is_extended_id=False, data=bytes(range(8)))
WANTED = [{"can_id": FRAME.arbitration_id, "can_mask": 0x7FF, "extended": False}]
OTHER = [{"can_id": 0x7FF, "can_mask": 0x7FF, "extended": False}]    # a sender reading something else


BATCH = 100


def _medians_us(cases: dict[str, tuple[Callable[[], object], Callable[[], object]]], calls: int) -> dict[str, float]:
    """Per case (setup, timed call): the median over ``calls`` of one timed call, in us; cases take turns by batch."""
    clock = time.perf_counter_ns
    samples: dict[str, list[int]] = {name: [] for name in cases}
    for _ in range(-(-calls // BATCH)):
        for name, (setup, call) in cases.items():
            out = samples[name]
            for _ in range(BATCH):
                setup()
                t0 = clock()
                call()
                out.append(clock() - t0)
    return {name: statistics.median(s) / 1e3 for name, s in samples.items()}


def _drain(*buses: can.BusABC) -> None:
    for bus in buses:
        while bus.recv(0) is not None:
            pass


def transport_us(calls: int = 20_000) -> dict[str, dict[str, float]]:
    """``{"udp_multicast": {...}, "hil_udp_multicast": {...}}``: recv, send, unpack, pack medians in us."""
    classes = {"udp_multicast": StockBus, INTERFACE: UdpMulticastBus}
    datagram = pack_message(FRAME)
    timestamp = time.time()
    cases: dict[str, tuple[Callable[[], object], Callable[[], object]]] = {
        "udp_multicast unpack": (_nothing, lambda: unpack_message(datagram, replace={"timestamp": timestamp},
                                                                  check=True)),
        "udp_multicast pack": (_nothing, lambda: pack_message(FRAME)),
        f"{INTERFACE} unpack": (_nothing, lambda: udp_wire.unpack_canonical(datagram, timestamp)),
        f"{INTERFACE} pack": (_nothing, lambda: udp_wire.pack(FRAME)),
    }
    medians = _medians_us(cases, calls)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # not a member: it receives nothing
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    for phase, filters in (("recv", WANTED), ("send", OTHER)):
        buses = {name: cls(channel=GROUP, port=PORT, hop_limit=0, can_filters=filters) for name, cls in classes.items()}
        try:
            if phase == "recv":   # one frame waiting before each call
                setup = functools.partial(raw.sendto, datagram, (GROUP, PORT))
                cases = {name: (setup, functools.partial(bus.recv, 1.0)) for name, bus in buses.items()}
            else:                 # the queues emptied before each call (python-can's bus gets its own frames)
                setup = functools.partial(_drain, *buses.values())
                cases = {name: (setup, functools.partial(bus.send, FRAME)) for name, bus in buses.items()}
            _drain(*buses.values())
            medians.update({f"{name} {phase}": us for name, us in _medians_us(cases, calls).items()})
        finally:
            for bus in buses.values():
                bus.shutdown()
    raw.close()
    return {name: {what: medians[f"{name} {what}"] for what in ("recv", "send", "unpack", "pack")} for name in classes}


def _nothing() -> None:
    """No set-up before an in-process call."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m hil.tools.bench.udp",
        description="Per-frame cost of python-can's udp_multicast and of hil_udp_multicast on this machine: recv "
                    "with a frame waiting, send, and the datagram's unpack and pack alone; medians in us, the two "
                    "interfaces in turns in one run. Runs in a private network namespace it makes for itself.",
        epilog="examples:\n  python -m hil.tools.bench.udp\n  python -m hil.tools.bench.udp --calls 50000 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=20_000, help="timed calls per figure (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.calls < 1:
        parser.error("--calls: expected a positive number of calls")
    reexec_in_private_netns()
    figures = transport_us(args.calls)
    if args.json:
        print(jsonout.dumps({"calls": args.calls, "us": figures}))
        return 0
    print(f"median us per call over {args.calls} calls")
    print(f"{'':20s} {'recv':>7s} {'send':>7s} {'unpack':>7s} {'pack':>7s}")
    for name, f in figures.items():
        print(f"{name:20s} {f['recv']:7.2f} {f['send']:7.2f} {f['unpack']:7.2f} {f['pack']:7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
