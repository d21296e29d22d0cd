"""`hil monitor`: a live terminal view of the bus, decoded passively (receive only) beside a running daemon.

The view is drawn with rich (``rich.live.Live``) from the same snapshot that
``--json`` prints, so what a person sees and what a log or test reads agree.
The bus is opened with the profile as it is, with receive filters for the
DBC's messages; nothing here ever calls ``send``.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from hil.transport.bus import BusError, is_ip_multicast, only_loopback, open_bus, profile_names, resolve_profile
from hil.cli.output import positive, print_json
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.tools.monitor import RATE_WINDOW_S, STALE_S, BusWatch

__all__ = ["EPILOG", "JSON_EVERY_S", "ONCE_S", "REFRESH_S", "add_parser", "render", "run"]

REFRESH_S = 0.25      # the terminal view
JSON_EVERY_S = 1.0    # one snapshot a second when not a terminal
ONCE_S = 1.0          # --once: listen this long, then one snapshot

EPILOG = f"""\
examples:
  hil demo --monitor                   # watch a demo: this view, in the demo's own network namespace
  hil monitor --bus can0               # a rig, beside the running daemon
  hil monitor --bus vcan               # SocketCAN vcan0
  hil monitor --duration 2 --json      # listen 2 s, print one JSON snapshot
  hil monitor --once --json | jq .controller

Not a terminal, or --json: one JSON snapshot a second (one at the end with --once or --duration).
Rates count the frames of the last {RATE_WINDOW_S:g} s; a message silent for more than {STALE_S:g} s is stale
(rate 0); age is the time since a message's last frame. No frame at all while listening: a warning
on stderr, and exit status 1 with --once or --duration.

On udp_multicast (the default bus) the traffic lives in the private, anonymous network namespace
of the `hil demo` that makes it: no other process can join that namespace, so run `hil demo --monitor`.
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("monitor", help="live view of the bus (receive only): state, position, pressures, timing",
                       description="Decode every DBC frame on the bus passively and show lifecycle state and fault, "
                                   "position and reference, tracking error, pressures, the valve command, spool "
                                   "feedback and amplifier flags, per-message frame rate and inter-arrival times, "
                                   "the daemon's overrun count and the rejected frames. Sends nothing.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=DEFAULT_DAEMON_CONFIG,
                   help="daemon YAML: its DBC and bus profile (default: %(default)s)")
    p.add_argument("--bus", metavar="PROFILE", help="bus profile: " + ", ".join(profile_names()) + ", or a YAML path")
    p.add_argument("--duration", type=positive(), metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--once", action="store_true", help=f"listen {ONCE_S:g} s, show one snapshot, exit")
    p.add_argument("--json", action="store_true", help="JSON snapshots instead of the terminal view")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    cfg = load_daemon_config(args.config)
    profile = resolve_profile(args.bus, "--bus", "bus") if args.bus else cfg.bus
    duration_s = ONCE_S if args.once else args.duration
    if is_ip_multicast(profile) and not only_loopback():
        print(f"hil monitor: the bus {_bus_label(profile)} is IP multicast, which runs only inside a private "
              "network namespace; a running `hil demo` has its own, private and anonymous one that no other "
              "process can join (a new namespace, e.g. unshare -n, holds no traffic at all): watch a demo with "
              "`hil demo --monitor`; a rig or vcan with `hil monitor --bus can0` / `--bus vcan`", file=sys.stderr)
        return 3
    codec = cfg.make_codec()
    watch = BusWatch(codec, cfg.signals)
    try:
        bus = open_bus(profile, [(codec.frame_id(n), codec.message(n).is_extended_frame) for n in codec.names])
    except BusError as exc:
        print(f"hil monitor: {exc}", file=sys.stderr)
        return 3
    stop = _StopFlag()
    json_mode = args.json or not sys.stdout.isatty()
    start = time.monotonic()

    def snapshot() -> dict[str, Any]:
        return {"elapsed_s": round(time.monotonic() - start, 3), "bus": _bus_label(profile), **watch.snapshot()}

    try:
        if json_mode:
            _listen(bus, watch, stop, start, duration_s, every_s=JSON_EVERY_S if duration_s is None else None,
                    show=lambda: print_json(snapshot()))
            if duration_s is not None:
                print_json(snapshot())
        else:
            with Live(render(snapshot()), console=Console(), auto_refresh=False) as live:
                _listen(bus, watch, stop, start, duration_s, every_s=REFRESH_S,
                        show=lambda: live.update(render(snapshot()), refresh=True))
                live.update(render(snapshot()), refresh=True)
    finally:
        bus.shutdown()
        stop.restore()
    if watch.frames_fed == 0:
        print(f"hil monitor: warning: no frame received in {time.monotonic() - start:.1f} s on "
              f"{_bus_label(profile)}: nothing is sending on this bus here (is the daemon running, on this bus and "
              "in this network namespace? a demo: `hil demo --monitor`)", file=sys.stderr)
        return 1 if duration_s is not None else 0
    return 0


def _listen(bus: Any, watch: BusWatch, stop: _StopFlag, start: float, duration_s: float | None, *,
            every_s: float | None, show: Any) -> None:
    """Receive and feed frames until stopped or ``duration_s``; call ``show`` every ``every_s`` seconds."""
    end = None if duration_s is None else start + duration_s
    next_show = start + every_s if every_s is not None else None
    while not stop.set:
        now = time.monotonic()
        if end is not None and now >= end:
            return
        if next_show is not None and now >= next_show:
            show()
            next_show += every_s
        due = min(t for t in (end, next_show, now + 0.05) if t is not None)
        msg = bus.recv(timeout=max(0.0, due - now))
        if msg is not None:
            watch.feed(msg)


class _StopFlag:
    """SIGINT/SIGTERM end the view cleanly (the last snapshot is still shown)."""

    def __init__(self) -> None:
        self.set = False
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, _signum: int, _frame: object) -> None:
        self.set = True

    def restore(self) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


def _bus_label(profile: dict[str, Any]) -> str:
    return f"{profile.get('interface', '(python-can default)')} {profile.get('channel', '')}".strip()


def render(snap: dict[str, Any]) -> Group:
    """The terminal view of one snapshot: the controller and the plant, then a table a message."""
    ctl = snap["controller"]
    head = Table.grid(padding=(0, 2))
    head.add_column(style="bold")
    head.add_column()
    state = "no ControllerStatus yet" if ctl is None else (
        f"[bold]{ctl['state']}[/bold]" + ("" if ctl["fault"] == "none" else f"  [red]fault {ctl['fault']}[/red]"))
    head.add_row("bus", f"{snap['bus']}   {snap['elapsed_s']:.1f} s")
    head.add_row("lifecycle", state)
    head.add_row("position", f"{_v(snap['position_mm'], 'mm', '+.3f')}   reference {_v(snap['reference_mm'], 'mm', '+.3f')}"
                             f"   error {_v(ctl and ctl['tracking_error_mm'], 'mm', '+.4f')}")
    p = snap["pressures"]
    head.add_row("pressures", "-" if p is None else
                 f"p1 {p['p1_bar']:.2f} bar   p2 {p['p2_bar']:.2f} bar" + ("  [red]invalid[/red]" if p["valid"] is False else ""))
    c, v = snap["command"], snap["valve"]
    enable = {True: "enabled", False: "disabled", None: ""}  # None: the command frame has no enable signal
    head.add_row("command", "-" if c is None else f"{c['spool_V']:+.3f} V  " + enable[c["enable"] if c else None])
    head.add_row("valve", "-" if v is None else
                 f"spool feedback {_v(v['spool_feedback_V'], 'V', '+.3f')}   " +
                 " ".join(k for k in ("command_timeout", "command_invalid", "saturated", "disabled") if v[k]) +
                 f"   rejected commands {_v(v['commands_rejected'], '', 'd')}")
    head.add_row("overruns", _v(ctl and ctl["overruns"], "", "d"))
    head.add_row("rejected", ", ".join(f"{k} {n}" for k, n in snap["rejected"].items()) or "none")
    if snap.get("frames_received") == 0:
        head.add_row("frames", "[red]none received yet[/red]")
    frames = Table(title=f"frames (rate: last {RATE_WINDOW_S:g} s; inter-arrival gaps: newest frames)",
                   title_justify="left")
    for col in ("message", "count", "rate [Hz]", "age [ms]", "gap p50 [ms]", "gap p99 [ms]", "gap max [ms]"):
        frames.add_column(escape(col), justify="left" if col == "message" else "right")  # "[ms]" is no markup tag
    for name, f in snap["frames"].items():
        gap = f["gap_ms"] or {}
        rate = "[red]stale[/red]" if f.get("stale") else _v(f["rate_hz"], "", ".1f")
        frames.add_row(name, str(f["count"]), rate, _v(f.get("age_ms"), "", ".0f"),
                       *(_v(gap.get(k), "", ".3f") for k in ("p50", "p99", "max")))
    return Group(head, frames)


def _v(value: float | None, unit: str, fmt: str) -> str:
    return "-" if value is None else f"{value:{fmt}}{(' ' + unit) if unit else ''}"
