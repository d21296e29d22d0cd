"""The transport's round trip for `hil doctor`: pings on PING_ID to a child process on the same bus profile,
which sends each back on ECHO_ID (IDs no shipped DBC uses); `python -m hil.tools.round_trip echo` is that child.
"""
from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict
from typing import Any

import can

from hil.transport.bus import BusError, open_bus
from hil.config import RealtimeConfig
from hil.metrics import DurationHistogram
from hil.realtime import apply_realtime, freeze_gc
from hil.tools.doctor import HISTOGRAM_MAX_US
from hil.errors import RoundTripError

__all__ = ["ECHO_GRACE_S", "ECHO_ID", "ECHO_READY_TIMEOUT_S", "IN_PROCESS_INTERFACES", "PING_ID", "echo",
           "EchoProcess", "measure_round_trip", "ping", "round_trip_skip_reason"]

#: the round trip's frames: standard IDs used by neither dbc/vccs.dbc nor dbc/rig_example.dbc
PING_ID, ECHO_ID = 0x7A0, 0x7A1


#: how long the last pings' echoes are waited for after the last ping was sent
ECHO_GRACE_S = 0.25


#: the echo process has this long to open its bus (it imports python-can and the project first)
ECHO_READY_TIMEOUT_S = 30.0


#: interfaces whose bus does not cross processes, and why
IN_PROCESS_INTERFACES = {
    "virtual": "the virtual profile is python-can's in-process bus: it cannot cross processes, so there is no "
               "round trip between two processes to measure",
}


def round_trip_skip_reason(profile: Mapping[str, Any]) -> str | None:
    """Why a bus profile has no round trip between two processes (None: it has one)."""
    interface = profile.get("interface")
    if interface is None:  # python-can's own conventions choose (profile env): ask them as can.Bus would
        try:
            interface = can.util.load_config(config=dict(profile)).get("interface")
        except can.CanInterfaceNotImplementedError:
            return None  # opening the bus will say what is wrong
    return IN_PROCESS_INTERFACES.get(interface)


class EchoProcess:
    """The far end of the round trip: a child process on the same bus profile that sends each ping back.

    Started before the measurement, so that its start-up (imports, the bus) does
    not share the CPUs with it; once its bus is open it applies the daemon's
    real-time settings itself (as a second daemon-like process would) and then
    sleeps in ``recv`` until a ping comes.  Raises :class:`RoundTripError` when it
    does not come up.
    """

    def __init__(self, profile: Mapping[str, Any], realtime: RealtimeConfig) -> None:
        self.child = subprocess.Popen(
            [sys.executable, "-m", "hil.tools.round_trip", "echo", json.dumps(dict(profile)), json.dumps(asdict(realtime))],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._counts: dict[str, Any] | None = None
        ready, _, _ = select.select([self.child.stdout], (), (), ECHO_READY_TIMEOUT_S)
        line = self.child.stdout.readline() if ready else ""
        if line.strip() != "ready":
            self.child.kill()
            _, err = self.child.communicate()
            last = (err or line).strip().splitlines()
            raise RoundTripError(f"the echo process did not open the bus (exit {self.child.returncode}): "
                                 f"{last[-1] if last else 'no output'}")

    def stop(self) -> dict[str, Any]:
        """SIGTERM to the echo process (this one's child, by its PID); what it counted.  Again: the same."""
        if self._counts is None:
            child = self.child
            if child.poll() is None:
                child.send_signal(signal.SIGTERM)
            try:
                out, err = child.communicate(timeout=10.0)
            except subprocess.TimeoutExpired:
                child.kill()
                out, err = child.communicate()
            try:
                self._counts = {**json.loads(out.strip().splitlines()[-1]), "exit_status": child.returncode}
            except (ValueError, IndexError):
                self._counts = {"received": None, "echoed": None, "exit_status": child.returncode,
                                "stderr": err.strip()[-2000:]}
        return self._counts


def measure_round_trip(profile: Mapping[str, Any], period_s: float, pings: int, echo_process: EchoProcess, *,
                       progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Ping ``echo_process`` over the bus profile (:func:`ping`), stop it, add what it counted.

    Raises :class:`hil.transport.bus.BusError` when this side cannot open the bus.
    """
    try:
        bus = open_bus(profile, [(ECHO_ID, False)])
        try:
            result = ping(bus, period_s, pings, progress=progress)
        finally:
            bus.shutdown()
    finally:
        counts = echo_process.stop()
    result["echo_process"] = counts
    return result


def ping(bus: can.BusABC, period_s: float, pings: int, *,
         progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Send ``pings`` frames on PING_ID at ``period_s`` (sequence number in the first 4 bytes); time each echo.

    An echo counts once, by its sequence number, if it arrives within ECHO_GRACE_S
    of the last ping; ``lost`` is what was sent and never came back, so
    ``pings_sent == echoed + lost`` always.  A ping the bus refused is counted in
    ``send_errors`` and not as sent; echoes of unknown or repeated numbers in ``stray``.
    """
    clock = time.perf_counter
    sent_at = [0.0] * pings
    answered = bytearray(pings)
    rtt = DurationHistogram(max_us=HISTOGRAM_MAX_US)
    counts = {"sent": 0, "echoed": 0, "stray": 0, "send_errors": 0}

    def receive_until(t_end: float) -> None:
        while (now := clock()) < t_end:
            msg = bus.recv(timeout=t_end - now)
            if msg is None:
                continue
            t_rx = clock()
            seq = int.from_bytes(msg.data[:4], "little") if len(msg.data) >= 4 else -1
            if 0 <= seq < pings and sent_at[seq] and not answered[seq]:
                answered[seq] = 1
                counts["echoed"] += 1
                rtt.record(t_rx - sent_at[seq])
            else:
                counts["stray"] += 1

    start = deadline = clock()
    for seq in range(pings):
        receive_until(deadline)
        msg = can.Message(arbitration_id=PING_ID, is_extended_id=False, data=seq.to_bytes(4, "little") + bytes(4))
        t_tx = clock()
        try:
            bus.send(msg)
        except can.CanError:
            counts["send_errors"] += 1
        else:
            sent_at[seq] = t_tx
            counts["sent"] += 1
        deadline = start + (seq + 1) * period_s
        if progress is not None and seq % 100 == 0:
            progress(seq / pings)
    receive_until(clock() + ECHO_GRACE_S)
    if progress is not None:
        progress(1.0)
    summary = rtt.summary()
    del summary["n"]
    return {"measured": True, "pings_sent": counts["sent"], "echoed": counts["echoed"],
            "lost": counts["sent"] - counts["echoed"], "stray": counts["stray"],
            "send_errors": counts["send_errors"], "period_s": period_s, "round_trip_us": summary}


class _Stopped(Exception):
    """SIGTERM in the echo process."""


def _raise_stopped(_signum: int, _frame: object) -> None:
    raise _Stopped


def echo(profile: Mapping[str, Any], realtime: RealtimeConfig) -> int:
    """The echo process's main: each ping back at once on ECHO_ID, until SIGTERM.

    Prints ``ready`` once its bus is open and the real-time settings applied,
    and at the end one JSON line of what it received and sent back.
    """
    signal.signal(signal.SIGTERM, _raise_stopped)  # out of the blocking recv at once
    bus = open_bus(profile, [(PING_ID, False)])
    received = echoed = 0
    try:
        apply_realtime(realtime)
        freeze_gc(realtime)
        print("ready", flush=True)
        while True:
            msg = bus.recv(timeout=None)
            if msg is None or msg.arbitration_id != PING_ID:
                continue
            received += 1
            try:
                bus.send(can.Message(arbitration_id=ECHO_ID, is_extended_id=False, data=msg.data))
                echoed += 1
            except can.CanError:
                pass  # counted: received - echoed
    except _Stopped:
        pass
    finally:
        bus.shutdown()
    print(json.dumps({"received": received, "echoed": echoed}), flush=True)
    return 0


if __name__ == "__main__":  # the echo process of measure_round_trip: python -m hil.tools.round_trip echo PROFILE_JSON
    if len(sys.argv) != 4 or sys.argv[1] != "echo":
        sys.exit("usage: python -m hil.tools.round_trip echo PROFILE_JSON REALTIME_JSON (the far end of hil doctor's round trip)")
    rt = json.loads(sys.argv[3])
    try:
        sys.exit(echo(json.loads(sys.argv[2]), RealtimeConfig(**{**rt, "cpu_affinity": tuple(rt["cpu_affinity"])})))
    except BusError as exc:
        sys.exit(str(exc))  # one line on stderr: the parent's reason
