"""`hil ctl`: operator control of a running daemon over its local Unix socket (no network listener).

Exit status: 0 the daemon did it, 1 the daemon refused (the reason on stderr),
2 no daemon listens at the socket path (or it did not answer).
"""
from __future__ import annotations

import argparse
import json
import socket
import time
import sys
from typing import Any

from hil import jsonout
from hil.cli.output import positive
from hil.daemon.operator_socket import DEFAULT_CONTROL_SOCKET
from hil.daemon.operator import ARGUMENTS, COMMANDS

__all__ = ["EPILOG", "EXIT_NO_DAEMON", "EXIT_OK", "EXIT_REFUSED", "add_parser", "readable", "request", "run"]

EXIT_OK, EXIT_REFUSED, EXIT_NO_DAEMON = 0, 1, 2

EPILOG = f"""\
commands:
  status   state, arming, fault, sensor freshness, position, reference, error, pressures, command, counts
  arm      allow the next start (inactive only)
  start    go active (refused unless armed, sensors fresh, position inside the soft limits)
  stop     the reference comes to rest over daemon.stop_ramp_s, then zero valve, inactive, disarmed
  estop    latch fault operator_estop: zero command at once (any state)
  reset    leave a latched fault for inactive, disarmed
  list     the gains controller.tuning marks tunable: value in force, range, changes so far
  get NAME one of them
  set NAME VALUE
           change it from the next control step (ramped over controller.tuning.ramp_s while active,
           so the command does not jump; refused outside its range); recorded, so replay follows

examples:
  hil ctl status
  hil ctl arm && hil ctl start
  hil ctl list
  hil ctl set law.k1_per_s 40
  hil ctl --socket /tmp/hil.sock stop
  hil ctl status --json | jq .position_mm

exit status: 0 done, 1 refused (reason on stderr), 2 no daemon at the socket
(default socket: {DEFAULT_CONTROL_SOCKET}, where the rig's unit puts it: deploy/vccs-hil.service)
"""


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ctl", help="operator control of a running daemon: status, arm, start, stop, estop, reset, "
                                   "list, get, set (gains tuned live)",
                       description="Send one operator command to a running `hil run` over its control socket "
                                   "and print the daemon's reply.",
                       epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cmd", choices=COMMANDS, metavar="COMMAND", help=" | ".join(COMMANDS))
    p.add_argument("arguments", nargs="*", metavar="ARG", help="get: NAME; set: NAME VALUE")
    p.add_argument("--socket", default=DEFAULT_CONTROL_SOCKET, metavar="PATH",
                   help="the daemon's control socket (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the daemon's reply as it came (one JSON object)")
    p.add_argument("--timeout", type=positive(), default=5.0, metavar="S", help="give up after S seconds (default: 5)")
    p.set_defaults(run=run)


def request(path: str, command: str, timeout_s: float = 5.0, **arguments: Any) -> dict[str, Any]:
    """Send one command (with its arguments, hil.daemon.operator.ARGUMENTS) to the daemon at ``path``; its reply.
    OSError when nobody listens or answers."""
    end = time.monotonic() + timeout_s
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        while True:  # a full listen backlog fails a timed connect at once (EAGAIN): try again until the timeout
            try:
                sock.connect(path)
                break
            except BlockingIOError:
                if time.monotonic() >= end:
                    raise TimeoutError("the daemon's listen backlog stayed full") from None
                time.sleep(0.005)
        try:
            sock.sendall(json.dumps({"cmd": command, **arguments}).encode() + b"\n")
        except BrokenPipeError:
            pass  # refused at once (busy): the daemon's reason is already in this socket's receive buffer
        with sock.makefile("rb") as stream:
            line = stream.readline()
    if not line:
        raise ConnectionError("the daemon closed the connection without a reply")
    return json.loads(line)


def _arguments(command: str, given: list[str]) -> dict[str, Any]:
    """The command's arguments from the command line (a value as a number); SystemExit with usage otherwise."""
    names = ARGUMENTS.get(command, ())
    if len(given) != len(names):
        shown = " ".join(n.upper() for n in names)
        raise SystemExit(f"hil ctl {command}: expected {'no arguments' if not names else shown}, got "
                         f"{' '.join(given) or 'none'} (hil ctl --help)")
    out: dict[str, Any] = dict(zip(names, given))
    if "value" in out:
        try:
            out["value"] = float(out["value"])
        except ValueError:
            raise SystemExit(f"hil ctl set: VALUE must be a number, got {out['value']!r}") from None
    return out


def run(args: argparse.Namespace) -> int:
    arguments = _arguments(args.cmd, args.arguments)
    try:
        reply = request(args.socket, args.cmd, args.timeout, **arguments)
    except PermissionError:
        print(f"hil ctl: permission denied on {args.socket}: the socket is mode 0660, so this user needs to be its "
              "owner or in its group (deploy/README.md)", file=sys.stderr)
        return EXIT_NO_DAEMON
    except TimeoutError:
        print(f"hil ctl: the daemon at {args.socket} did not answer within {args.timeout:g} s (--timeout); a "
              "request it had not taken by then is not applied", file=sys.stderr)
        return EXIT_NO_DAEMON
    except (OSError, ValueError) as exc:
        what = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        print(f"hil ctl: no daemon answers at {args.socket}: {what} (is `hil run` running with "
              f"--control-socket {args.socket} or daemon.control_socket set?)", file=sys.stderr)
        return EXIT_NO_DAEMON
    if args.json:
        print(jsonout.dumps(reply))
    else:
        print(readable(reply))
    if not reply.get("ok"):
        print(f"hil ctl {args.cmd}: refused: {reply.get('reason', 'no reason given')}", file=sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK


def readable(reply: dict[str, Any]) -> str:
    """The reply as a few lines for a person: state first, then what happened or the status fields."""
    state = reply.get("state", "?")
    head = f"state {state}" + (", armed" if reply.get("armed") else "")
    if reply.get("fault"):
        head += f", fault {reply['fault']}"
        if reply.get("fault_reason"):
            head += f": {reply['fault_reason']}"
    lines = [head]
    if "message" in reply:
        lines.append(reply["message"])
    if reply.get("cmd") == "status" and reply.get("ok"):
        lines += _status_lines(reply)
    if reply.get("cmd") == "list" and reply.get("ok"):
        lines += [_gain_line(name, g) for name, g in reply["parameters"].items()] or \
            ["no tunable gains (controller.tuning.parameters)"]
        lines += [f"changed at control step {c['step']}: {c['name']} -> {c['value']:g}"
                  + (" (ramped)" if c["ramp"] else "") for c in reply["changes"]]
    if reply.get("cmd") == "get" and reply.get("ok"):
        lines.append(_gain_line(reply["name"], reply))
    return "\n".join(lines)


def _gain_line(name: str, g: dict[str, Any]) -> str:
    ramp = f", ramping to {g['ramping_to']:g}" if g.get("ramping_to") is not None else ""
    return f"{name} = {g['value']:g} (range {g['min']:g} .. {g['max']:g}{ramp})"


def _status_lines(r: dict[str, Any]) -> list[str]:
    s = r["sensors"]
    fresh = "fresh" if s["fresh"] else "NOT fresh"
    lines = [f"sensors {fresh}: encoder {_ms(s['encoder_age_ms'])}, pressures {_ms(s['pressure_age_ms'])} "
             f"(limit {s['stale_timeout_ms']:g} ms)",
             f"position {_num(r['position_mm'], 'mm')}, reference {_num(r['reference_mm'], 'mm')}, "
             f"error {_num(r['error_mm'], 'mm')}",
             f"p1 {r['p1_bar']:.2f} bar, p2 {r['p2_bar']:.2f} bar; command {r['command_V']:+.3f} V "
             f"({'enabled' if r['enabled'] else 'disabled'}), spool feedback {r['spool_feedback_V']:+.3f} V"]
    if r.get("stopping"):
        lines.append(f"stopping: at rest at {r['stopping']['rest_mm']:.3f} mm in {r['stopping']['at_rest_in_s']:.3f} s")
    c = r["counts"]
    lines.append("received " + (", ".join(f"{n} {k}" for n, k in c["received"].items()) or "nothing")
                 + "; sent " + (", ".join(f"{n} {k}" for n, k in c["sent"].items()) or "nothing"))
    lines.append(f"rejected {', '.join(f'{n} {k}' for n, k in c['rejected'].items()) or 'none'}; overruns "
                 f"{c['overruns']}, missed samples {c['missed_samples']}, tx errors {c['tx_errors']}")
    tuning = r.get("tuning") or {}
    if tuning.get("gains"):
        lines.append("tunable gains: " + ", ".join(f"{n} {v:g}" for n, v in tuning["gains"].items())
                     + f" ({tuning['changes']} changed live)")
    lines.append(f"auto start {'on' if r['auto_start'] else 'off'}, listen-only {'on' if r['listen_only'] else 'off'}, "
                 f"up {r['uptime_s']:.1f} s, faults so far {len(r['faults'])}")
    return lines


def _ms(v: float | None) -> str:
    return "never" if v is None else f"{v:.1f} ms old"


def _num(v: float | None, unit: str) -> str:
    return "-" if v is None else f"{v:.3f} {unit}"
