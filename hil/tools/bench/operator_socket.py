"""E-stop over the operator socket beside many hostile clients (issue 18: 200 concurrent clients, e-stop still
answered within 100 ms of wall time on an idle machine).

``hil bench operator-socket [--clients 200] [--estops 50] [--json]`` (its options: hil.cli.bench_cmd)

Three processes, as on a rig:

* the **daemon**: the real :class:`hil.daemon.operator_socket.ControlServer` with the daemon's settings
  (``MAX_CLIENTS``, the 2 s reply and 10 s client timeouts), its socket in a temporary directory, and an
  emulated control loop at 1 kHz in a thread: it tests the request deque once per period and takes, applies and
  answers one request per iteration, as ``hil.daemon.runner.BusRunner`` does (an e-stop latches a fault, a
  later one finds it latched). It also counts the serving threads (the slots in use) every 20 ms and the
  loop's lateness per period;
* the **hostile clients**: one process, one non-blocking socket each in a selector loop, of three kinds taking
  turns in connection order: ``idle`` (connects and sends nothing), ``dribble`` (one byte of an unfinished
  request every ``--dribble-s``, never a newline) and ``flood`` (garbage lines as fast as the socket takes them,
  reading the refusals back). A client the daemon refuses (``busy``) or drops comes back after
  ``--reconnect-s`` (about: +-50 % jitter), unless ``--no-reconnect``;
* the **operator**: this process sends ``estop`` with the client it is given (`hil bench operator-socket`: the
  one of ``hil ctl``, :func:`hil.cli.ctl_cmd.request`, a connection per request), ``--estops`` times, one every
  ``--interval-s``: the wall time from connect to the reply line, and the outcome: answered (``ok``), refused
  ``busy``, refused for another reason, or no answer (an error, the ``--timeout``).

First a quiet phase (no hostile client), then the hostile clients connect; once every one of them has got a
connection from the kernel once and ``--settle-s`` has passed, the hostile phase's e-stops. The target: every
e-stop of the hostile phase answered, the slowest within 100 ms. A refused e-stop misses it, however fast the
refusal came. Exit status 1 when the target is not met. A benchmark, not a test: timings on a shared machine
are noisy.
"""
from __future__ import annotations

import errno
import logging
import multiprocessing
import os
import random
import selectors
import socket
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from collections.abc import Callable
from typing import Any

from hil.daemon import operator_socket
from hil.daemon.operator import COMMANDS
from hil.metrics import percentile

__all__ = ["KINDS", "TARGET_MS", "Client", "measure", "table"]

#: issue 18: an e-stop beside 200 hostile clients is answered within this much wall time
TARGET_MS = 100.0
KINDS = ("idle", "dribble", "flood")
LOOP_PERIOD_S = 1e-3
SLOT_SAMPLE_S = 0.02
#: what a flooder sends, over and over: lines the daemon must refuse, none of them a request that reaches the loop
FLOOD_LINES = (b"\x00\xff\xfe garbage garbage garbage\n", b'{"cmd": "fly"}\n', b"[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]\n",
               b'{"cmd": "estop", "force": true}\n', b"not json at all " * 8 + b"\n")
FLOOD_CHUNK = b"".join(FLOOD_LINES) * 16
#: what a dribbler sends, one byte at a time: an unfinished request, then blanks (never a newline)
DRIBBLE = b'{"cmd": "sta'
#: how the daemon's refusal of a client beyond MAX_CLIENTS begins (hil.daemon.operator_socket._refuse)
BUSY = b'{"ok": false, "reason": "busy'
#: the operator's client: (socket path, command, timeout in s) -> the daemon's reply; OSError or ValueError when
#: there is none (`hil bench operator-socket` passes hil ctl's own, hil.cli.ctl_cmd.request)
Client = Callable[[str, str, float], dict[str, Any]]


# ------------------------------------------------------------------ measurement
def measure(client: Client, *, clients: int = 200, estops: int = 50, interval_s: float = 0.1, dribble_s: float = 3.0,
            reconnect_s: float | None = 1.0, settle_s: float = 1.0, timeout_s: float = 5.0) -> dict[str, Any]:
    """The benchmark's JSON object (see the module docstring), the e-stops sent with ``client``; ``reconnect_s``
    None: refused clients stay away."""
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no thread of this one copied into them
    start = time.monotonic()
    load0 = _loadavg()
    with tempfile.TemporaryDirectory(prefix="hil-bench-ctl-") as tmp:
        path = str(Path(tmp) / "control.sock")
        daemon_end, daemon_pipe = ctx.Pipe()
        daemon = ctx.Process(target=_daemon, args=(path, daemon_pipe), name="hil-bench-daemon", daemon=True)
        hostile_end = hostile_pipe = hostile = None
        try:
            daemon.start()
            _expect(daemon_end, "ready", 30.0, "the daemon process")
            quiet = _estops(client, path, estops, interval_s, timeout_s)
            _phase(daemon_end, "connecting")
            if clients:
                hostile_end, hostile_pipe = ctx.Pipe()
                hostile = ctx.Process(target=_hostile, name="hil-bench-hostile", daemon=True,
                                      args=(path, clients, dribble_s, reconnect_s, hostile_pipe))
                hostile.start()
                connected = _expect(hostile_end, "connected", 60.0, "the hostile clients")[1]
                time.sleep(settle_s)
            else:
                connected = 0.0
            _phase(daemon_end, "hostile")
            loaded = _estops(client, path, estops, interval_s, timeout_s)
            _phase(daemon_end, "after")
            hostile_stats = None
            if hostile is not None:
                hostile_end.send("stop")
                hostile_stats = _expect(hostile_end, "stats", 30.0, "the hostile clients")[1]
            daemon_end.send(("stop",))
            daemon_stats = _expect(daemon_end, "stats", 30.0, "the daemon process")[1]
        finally:
            for proc in (hostile, daemon):
                if proc is not None:
                    proc.join(5.0)
                    if proc.is_alive():
                        proc.terminate()  # a child of this benchmark, by its handle
                        proc.join(5.0)
    hostile_estop = _estop_summary(loaded)
    answered_ms = hostile_estop["answered_ms"]["max"]
    met = hostile_estop["answered"] == estops and answered_ms is not None and answered_ms <= TARGET_MS
    mix = Counter(_kind(i) for i in range(clients))
    return {
        "max_clients": operator_socket.MAX_CLIENTS,
        "clients": {"total": clients, **{k: mix[k] for k in KINDS}, "dribble_s": dribble_s,
                    "reconnect_s": reconnect_s, "all_connected_after_s": round(connected, 3)},
        "estops_per_phase": estops, "interval_s": interval_s, "settle_s": settle_s, "timeout_s": timeout_s,
        "quiet": {"estop": _estop_summary(quiet), "daemon": daemon_stats["quiet"]},
        "hostile": {"estop": hostile_estop, "daemon": daemon_stats["hostile"], "clients": hostile_stats},
        "daemon_log": daemon_stats["log"],
        "target": {"figure": "e-stop answered beside the hostile clients, max [ms]", "limit_ms": TARGET_MS,
                   "answered": hostile_estop["answered"], "of": estops, "max_ms": answered_ms, "met": met},
        "cpu_count": os.cpu_count(), "loadavg_at_start": load0, "loadavg_at_end": _loadavg(),
        "wall_s": round(time.monotonic() - start, 1),
    }


def _estops(client: Client, path: str, n: int, interval_s: float, timeout_s: float) -> list[dict[str, Any]]:
    """``n`` e-stops through ``client``, one every ``interval_s``: per e-stop its outcome and wall time."""
    out = []
    clock = time.perf_counter
    next_at = clock()
    for _ in range(n):
        t0 = clock()
        try:
            reply = client(path, "estop", timeout_s)
        except (OSError, ValueError) as exc:
            outcome, reason = "no_answer", f"{type(exc).__name__}: {exc}"
        else:
            reason = str(reply.get("reason", ""))
            outcome = ("answered" if reply.get("ok") and reply.get("cmd") == "estop"
                       else "refused_busy" if reason.startswith("busy") else "refused")
        out.append({"outcome": outcome, "ms": (clock() - t0) * 1e3, "reason": reason or None})
        next_at += interval_s
        time.sleep(max(0.0, next_at - clock()))
    return out


def _stats_ms(samples: list[float]) -> dict[str, float | None]:
    if not samples:
        return {"p50": None, "p95": None, "max": None, "n": 0}
    return {"p50": round(percentile(samples, 50), 3), "p95": round(percentile(samples, 95), 3),
            "max": round(max(samples), 3), "n": len(samples)}


def _estop_summary(estops: list[dict[str, Any]]) -> dict[str, Any]:
    by = Counter(e["outcome"] for e in estops)
    reasons = Counter(e["reason"] for e in estops if e["outcome"] in ("refused", "no_answer"))
    return {"sent": len(estops), "answered": by["answered"], "refused_busy": by["refused_busy"],
            "refused_other": by["refused"], "no_answer": by["no_answer"],
            "answered_ms": _stats_ms([e["ms"] for e in estops if e["outcome"] == "answered"]),
            "refused_ms": _stats_ms([e["ms"] for e in estops if e["outcome"] in ("refused_busy", "refused")]),
            "all_ms": _stats_ms([e["ms"] for e in estops]),
            "other_reasons": dict(reasons.most_common(5)),
            "outcomes": "".join({"answered": "a", "refused_busy": "b", "refused": "r", "no_answer": "x"}[e["outcome"]]
                                for e in estops)}


def _phase(conn: Any, name: str) -> None:
    """Tell the daemon process which phase its loop figures belong to from now on."""
    conn.send(("phase", name))
    _expect(conn, "phase", 5.0, "the daemon process")


def _expect(conn: Any, tag: str, timeout_s: float, who: str) -> tuple:
    if not conn.poll(timeout_s):
        raise RuntimeError(f"hil bench operator-socket: {who} did not report {tag!r} within {timeout_s:g} s")
    msg = conn.recv()
    if msg[0] == "error":
        raise RuntimeError(f"hil bench operator-socket: {who} failed: {msg[1]}")
    if msg[0] != tag:
        raise RuntimeError(f"hil bench operator-socket: {who} reported {msg[0]!r}, expected {tag!r}")
    return msg


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _kind(i: int) -> str:
    return KINDS[i % len(KINDS)]


# --------------------------------------------------------------- the daemon side
class _LogCount(logging.Handler):
    """Counts what the control socket logs (a timed-out client is a warning), instead of printing it."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.counts: Counter[str] = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        self.counts[f"{record.levelname.lower()}: {record.getMessage()[:80]}"] += 1


def _daemon(path: str, conn: Any) -> None:
    """The daemon process: the real ControlServer, a 1 kHz loop thread that serves it, until told to stop."""
    try:
        counter = _LogCount()
        socket_log = logging.getLogger(operator_socket.__name__)
        socket_log.addHandler(counter)
        socket_log.setLevel(logging.INFO)
        socket_log.propagate = False
        server = operator_socket.ControlServer(path, commands=COMMANDS)
        phase = ["quiet"]
        stats = {name: {"wall_s": 0.0, "cpu_pct": 0.0, "iterations": 0, "late_max_ms": 0.0, "late_over_1ms": 0,
                        "late_over_10ms": 0, "served": Counter(), "slots": []}
                 for name in ("quiet", "connecting", "hostile", "after")}
        stop = threading.Event()
        loop = threading.Thread(target=_loop, args=(server, phase, stats, stop), name="hil-bench-loop", daemon=True)
        loop.start()
        conn.send(("ready",))
        began = (time.monotonic(), time.process_time())
        while True:
            msg = conn.recv()
            now = (time.monotonic(), time.process_time())
            s = stats[phase[0]]
            s["wall_s"], s["cpu_pct"] = now[0] - began[0], 100.0 * (now[1] - began[1]) / max(now[0] - began[0], 1e-9)
            began = now
            if msg[0] != "phase":
                break
            phase[0] = msg[1]
            conn.send(("phase",))
        stop.set()
        loop.join(5.0)
        server.close()
        out = {}
        for name, s in stats.items():
            slots = s.pop("slots")
            out[name] = {**s, "served": dict(s["served"]), "late_max_ms": round(s["late_max_ms"], 3),
                         "wall_s": round(s["wall_s"], 3), "cpu_pct": round(s["cpu_pct"], 1),
                         "slots_in_use": {"min": min(slots, default=None), "p50": percentile(slots, 50) if slots
                                          else None, "max": max(slots, default=None), "samples": len(slots)}}
        conn.send(("stats", {**out, "log": dict(counter.counts.most_common(10))}))
    except Exception as exc:  # noqa: BLE001 - reported to the benchmark, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


def _loop(server: operator_socket.ControlServer, phase: list[str], stats: dict, stop: threading.Event) -> None:
    """The control loop's part in it: one request per 1 ms period, taken, applied and answered by this thread."""
    requests = server.requests
    clock = time.perf_counter
    fault: str | None = None
    next_at = next_sample = clock()
    while not stop.is_set():
        next_at += LOOP_PERIOD_S
        delay = next_at - clock()
        if delay > 0:
            time.sleep(delay)
        now = clock()
        s = stats[phase[0]]
        s["iterations"] += 1
        late = now - next_at
        if late > s["late_max_ms"] / 1e3:
            s["late_max_ms"] = late * 1e3
        s["late_over_1ms"] += late > 1e-3
        s["late_over_10ms"] += late > 10e-3
        if late > LOOP_PERIOD_S:
            next_at = now  # a late loop does not run the missed periods back to back
        if requests:
            request = requests.popleft()
            if request.take():  # else its client stopped waiting: dropped, never applied
                s["served"][request.command] += 1
                head = {"ok": True, "cmd": request.command, "state": "fault" if fault else "inactive",
                        "armed": False, "fault": fault}
                if request.command == "estop":
                    message = ("already in fault operator_estop: the valve is at zero" if fault
                               else "fault operator_estop latched: zero command sent")
                    fault = "operator_estop"
                    request.answer({**head, "state": "fault", "fault": fault, "message": message})
                else:
                    request.answer({**head, "message": "emulated loop"})
        if now >= next_sample:
            next_sample = now + SLOT_SAMPLE_S
            s["slots"].append(sum(1 for t in threading.enumerate() if t.name == "hil-ctl-client"))


# -------------------------------------------------------------- the hostile side
class _Client:
    __slots__ = ("kind", "sock", "due", "sent", "ever")

    def __init__(self, kind: str, due: float) -> None:
        self.kind, self.sock, self.due, self.sent, self.ever = kind, None, due, 0, False


def _hostile(path: str, n: int, dribble_s: float, reconnect_s: float | None, conn: Any) -> None:
    """The hostile clients, one non-blocking socket each in one selector loop, until told to stop."""
    try:
        rng = random.Random(18)
        sel = selectors.DefaultSelector()
        clients = [_Client(_kind(i), 0.0) for i in range(n)]
        counts: Counter[str] = Counter()
        per_kind = {k: Counter() for k in KINDS}
        t0 = time.monotonic()
        connected_at: float | None = None

        def drop(c: _Client, why: str, now: float) -> None:
            sel.unregister(c.sock)
            c.sock.close()
            c.sock = None
            per_kind[c.kind][why] += 1
            c.due = now + reconnect_s * rng.uniform(0.5, 1.5) if reconnect_s is not None else float("inf")

        def try_connect(c: _Client, now: float) -> None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.setblocking(False)
            err = sock.connect_ex(path)
            if err:
                sock.close()
                counts["connect_full_backlog" if err in (errno.EAGAIN, errno.EWOULDBLOCK) else
                       f"connect_{errno.errorcode.get(err, err)}"] += 1
                c.due = now + rng.uniform(0.002, 0.02)
                return
            c.sock, c.ever = sock, True
            per_kind[c.kind]["connects"] += 1
            if c.kind == "dribble":
                c.due = now + rng.uniform(0.0, dribble_s)
            else:
                c.due = float("inf")
            sel.register(sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if c.kind == "flood" else 0), c)

        while not conn.poll(0):
            now = time.monotonic()
            for c in clients:
                if c.due <= now:
                    if c.sock is None:
                        try_connect(c, now)
                    else:  # a dribbler's next byte
                        byte = DRIBBLE[c.sent:c.sent + 1] or b" "
                        try:
                            c.sock.send(byte)
                            c.sent += 1
                            per_kind["dribble"]["bytes_sent"] += 1
                        except BlockingIOError:
                            pass
                        except OSError:
                            drop(c, "dropped", now)
                            continue
                        c.due = now + dribble_s
            if connected_at is None and all(c.ever for c in clients):
                connected_at = now - t0
                conn.send(("connected", connected_at))
            due = min((c.due for c in clients), default=now + 0.05)
            for key, mask in sel.select(max(0.0, min(0.05, due - now))):
                c = key.data
                if c.sock is None:
                    continue
                if mask & selectors.EVENT_READ:
                    try:
                        data = c.sock.recv(65536)
                    except BlockingIOError:
                        data = None
                    except OSError:
                        data = b""
                    if data == b"" or (data and data.startswith(BUSY)):  # the refusal is all a refused one gets
                        drop(c, "dropped" if data == b"" else "told_busy", now)
                        continue
                    if data:
                        per_kind[c.kind]["bytes_received"] += len(data)
                if mask & selectors.EVENT_WRITE:
                    try:
                        per_kind["flood"]["bytes_sent"] += c.sock.send(FLOOD_CHUNK)
                    except BlockingIOError:
                        pass
                    except OSError:
                        drop(c, "dropped", now)
        conn.recv()
        open_now = Counter(c.kind for c in clients if c.sock is not None)
        for c in clients:
            if c.sock is not None:
                c.sock.close()
        conn.send(("stats", {"per_kind": {k: {**per_kind[k], "open_at_end": open_now[k]} for k in KINDS},
                             **counts}))
    except Exception as exc:  # noqa: BLE001 - reported to the benchmark, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))


# ------------------------------------------------------------------------- output
def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def table(result: dict[str, Any]) -> str:
    c = result["clients"]
    again = "stay away" if c["reconnect_s"] is None else f"come back after ~{c['reconnect_s']:g} s"
    lines = [f"operator socket: {c['total']} hostile clients ({c['idle']} idle, {c['dribble']} dribbling 1 byte / "
             f"{c['dribble_s']:g} s, {c['flood']} flooding garbage lines; refused or dropped ones {again}), "
             f"MAX_CLIENTS {result['max_clients']}, {result['cpu_count']} cores, load {result['loadavg_at_start']}",
             f"{result['estops_per_phase']} e-stops per phase through hil ctl's client, one every "
             f"{result['interval_s']:g} s; wall time connect -> reply [ms]",
             f"{'phase':<9}{'answered':>9}{'busy':>6}{'refused':>8}{'no ans.':>8}{'p50':>9}{'p95':>9}{'max':>9}"
             f"{'refusal p50':>13}{'max':>9}   slots in use p50/max"]
    for name in ("quiet", "hostile"):
        e, d = result[name]["estop"], result[name]["daemon"]
        a, r, slots = e["answered_ms"], e["refused_ms"], d["slots_in_use"]
        lines.append(f"{name:<9}{e['answered']:>9}{e['refused_busy']:>6}{e['refused_other']:>8}{e['no_answer']:>8}"
                     f"{_ms(a['p50']):>9}{_ms(a['p95']):>9}{_ms(a['max']):>9}{_ms(r['p50']):>13}{_ms(r['max']):>9}"
                     f"   {slots['p50'] if slots['p50'] is not None else '-'}/{slots['max'] if slots['max'] is not None else '-'}"
                     f" of {result['max_clients']}")
    for name in ("quiet", "hostile"):
        d = result[name]["daemon"]
        lines.append(f"daemon process, {name}: {d['cpu_pct']:.0f} % CPU over {d['wall_s']:.1f} s; loop (emulated, "
                     f"1 kHz): {d['iterations']} periods, latest {d['late_max_ms']:.2f} ms, "
                     f"{d['late_over_1ms']} over 1 ms, {d['late_over_10ms']} over 10 ms late; served "
                     + (", ".join(f"{n} {k}" for k, n in d["served"].items()) or "nothing"))
    h = result["hostile"]["clients"]
    if h:
        parts = [f"{k}: {v.get('connects', 0)} connects, {v.get('told_busy', 0)} told busy, {v.get('dropped', 0)} "
                 f"dropped, {v.get('open_at_end', 0)} open at end" for k, v in h["per_kind"].items()]
        lines.append("hostile clients: " + "; ".join(parts)
                     + f"; {h.get('connect_full_backlog', 0)} connects found the listen backlog full; all connected "
                       f"once after {c['all_connected_after_s']:g} s")
    reasons = {**result["hostile"]["estop"]["other_reasons"]}
    if reasons:
        lines.append("other outcomes of hostile-phase e-stops: " + "; ".join(f"{n}x {r}" for r, n in reasons.items()))
    t = result["target"]
    e = result["hostile"]["estop"]
    verdict = "MET" if t["met"] else "NOT MET"
    lines.append(f"verdict: e-stop beside {c['total']} hostile clients answered within {t['limit_ms']:g} ms: "
                 f"{verdict}: {t['answered']} of {t['of']} answered (max {_ms(t['max_ms'])} ms), "
                 f"{e['refused_busy']} refused busy, {e['refused_other']} refused otherwise, {e['no_answer']} "
                 "without an answer")
    return "\n".join(lines)


