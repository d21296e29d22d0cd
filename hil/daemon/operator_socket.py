"""The daemon's operator control socket (`hil ctl`): AF_UNIX, mode 0660, one JSON object per line.

Why threads and a queue: the control loop must not pay for the socket.  A
small thread blocks in ``accept`` (no wake-ups while nobody talks to the
daemon) and gives each client a thread of its own (at most MAX_CLIENTS at once:
a slow, stuck or flooding client costs only itself), which parses and checks
each request and appends it to a deque.  A client has ``client_timeout_s`` for
each whole request line (from its connect or its last reply; a byte now and
then does not keep it), MAX_BAD_LINES refused lines in a row close it, and when
every slot is taken a newcomer takes the slot of the client that has gone
longest without a request in flight (idle or dribbling for at least
EVICT_AFTER_S): so hostile clients, however many, cannot keep `hil ctl estop`
out.  The
loop tests that deque once per iteration (an empty-deque truth test, tens of
nanoseconds) and, when a request is there, applies it between two frames and
hands the reply back.  So a request takes effect at most one loop iteration
later (the receive timeout is at most one control period), is applied by the
one thread that owns the daemon's state (no lock on the per-frame path), and
its reply tells what the loop really did.  A request the loop has not taken
when its client's wait ends (``reply_timeout_s``) is withdrawn: it is never
applied later, when nobody is waiting for it.

Protocol: ``{"cmd": "start"}`` in (a command with arguments carries them as keys of its own, e.g.
``{"cmd": "set", "name": "law.k1_per_s", "value": 40}``), a JSON object out on one line, e.g.
``{"ok": false, "cmd": "start", "state": "inactive", "reason": "not armed: ..."}``.
A connection may send several requests.  There is no network listener.

The socket file: created with mode 0660 (umask set around ``bind``, then
chmod); a socket file left by a dead daemon (nobody accepts on it) is
replaced; one a live daemon listens on makes start-up fail with a clear error;
anything that is not a socket is never removed.  Closing removes the file.
"""
from __future__ import annotations

import json
import logging
import os
import select
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any

from hil.errors import ControlError

__all__ = ["DEFAULT_CONTROL_SOCKET", "EVICT_AFTER_S", "MAX_BAD_LINES", "MAX_CLIENTS", "MAX_REQUEST_BYTES",
           "SOCKET_MODE", "THREAD_STACK_BYTES", "ControlServer", "Request"]

log = logging.getLogger(__name__)

SOCKET_MODE = 0o660
#: where `hil ctl` looks by default: the systemd unit's RuntimeDirectory (deploy/vccs-hil.service)
DEFAULT_CONTROL_SOCKET = "/run/vccs-hil/control.sock"
MAX_REQUEST_BYTES = 4096
#: JSON nesting a request may have (a request is one flat object: {"cmd": NAME})
MAX_REQUEST_DEPTH = 8
#: clients served at once; beyond, a newcomer takes the slot of the client longest without a request in flight
MAX_CLIENTS = 16
#: a client idle (or dribbling) at least this long may lose its slot to a newcomer when all are taken (a
#: client that means it sends its request at once: hil ctl within microseconds of its connect)
EVICT_AFTER_S = 0.02
#: refused request lines in a row (not JSON, unknown command, ...) before the connection is closed
MAX_BAD_LINES = 8
#: the listen backlog: connects beyond it fail at once (EAGAIN) instead of waiting for accept
LISTEN_BACKLOG = socket.SOMAXCONN
THREAD_STACK_BYTES = 512 * 1024


class Request:
    """One checked request on its way to the control loop, and the loop's reply on its way back."""

    __slots__ = ("command", "arguments", "reply", "_done", "_lock", "_state")

    def __init__(self, command: str, arguments: dict[str, Any] | None = None) -> None:
        self.command = command
        self.arguments = arguments or {}  # the command's own keys (hil.daemon.operator.ARGUMENTS), checked
        self.reply: dict[str, Any] | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._state = "queued"  # -> "taken" by the loop, or -> "withdrawn" by its client's thread

    @property
    def withdrawn(self) -> bool:
        """Its client stopped waiting before the loop took it."""
        return self._state == "withdrawn"

    def take(self) -> bool:
        """Called by the control loop before it applies the request: False when its client stopped waiting
        (the loop then drops it, unapplied)."""
        with self._lock:
            if self._state == "withdrawn":
                return False
            self._state = "taken"
            return True

    def answer(self, reply: dict[str, Any]) -> None:
        """Called by the control loop once the request is applied."""
        self.reply = reply
        self._done.set()

    def wait(self, timeout_s: float, gone: Callable[[], bool] = lambda: False,
             every_s: float = 0.05) -> dict[str, Any] | None:
        """The reply, or None with the request withdrawn after ``timeout_s``, or as soon as ``gone()`` (asked every
        ``every_s``) says its client hung up; unless the loop took it in time: then the reply it is writing."""
        end = time.monotonic() + timeout_s
        while not self._done.wait(max(0.0, min(every_s, end - time.monotonic()))):
            if time.monotonic() >= end or gone():
                with self._lock:
                    if self._state == "queued":
                        self._state = "withdrawn"
                        return None
                return self.reply if self._done.wait(timeout_s) else None
        return self.reply


class _Client:
    """One connection's slot: since when it has had no request in flight, and whether one is in flight now."""

    __slots__ = ("conn", "idle_since", "in_flight")

    def __init__(self, conn: socket.socket) -> None:
        self.conn, self.idle_since, self.in_flight = conn, time.monotonic(), False


class ControlServer:
    """Listens on ``path``; the control loop pops ``requests`` and answers each one."""

    def __init__(self, path: str | Path, *, commands: Collection[str], reply_timeout_s: float = 2.0,
                 client_timeout_s: float = 10.0, arguments: Mapping[str, tuple[str, ...]] | None = None) -> None:
        self.path = Path(path)
        self.commands = tuple(commands)
        #: command -> the keys it takes beside "cmd" (a gain's name, a value): present, all of them, nothing else
        self.arguments = dict(arguments or {})
        self.reply_timeout_s = reply_timeout_s
        self.client_timeout_s = client_timeout_s
        #: filled by the socket thread, emptied by the control loop (deque append/popleft are thread-safe)
        self.requests: deque[Request] = deque()
        self._sock = _listen(self.path)
        self._inode = os.stat(self.path).st_ino
        self._closed = False
        self._clients: set[_Client] = set()
        self._clients_lock = threading.Lock()
        #: connections closed to make room for a newcomer (the socket was full)
        self.evicted = 0
        self._thread = _start_thread(self._accept_loop, "hil-ctl")
        log.info("control socket at %s (mode %o)", self.path, SOCKET_MODE)

    def close(self) -> None:
        """Stop listening, answer what is still queued, remove the socket file (if it is still ours)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)  # wakes the thread out of accept()
        except OSError:
            pass
        self._sock.close()
        self._thread.join(1.0)  # a client mid-conversation may hold it; it is a daemon thread
        while self.requests:
            self.requests.popleft().answer({"ok": False, "reason": "the daemon is shutting down"})
        try:
            if os.stat(self.path).st_ino == self._inode:
                self.path.unlink()
        except FileNotFoundError:
            pass

    # ------------------------------------------------------- socket thread
    def _accept_loop(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return  # closed
            client = self._admit(conn)
            if client is None:
                _refuse(conn, f"busy: {MAX_CLIENTS} clients are connected, each with a request in flight or "
                              f"new within {EVICT_AFTER_S:g} s; try again")
                continue
            try:
                _start_thread(lambda c=client: self._client(c), "hil-ctl-client")
            except RuntimeError as exc:  # no thread to be had: this client is refused, the daemon goes on
                self._leave(client)
                _refuse(conn, f"cannot serve a client now: {exc}")

    def _admit(self, conn: socket.socket) -> _Client | None:
        """A slot for ``conn``: a free one, or the one of the client longest without a request in flight (idle
        or dribbling at least EVICT_AFTER_S), whose connection is shut down; None when every client is busy or
        new."""
        with self._clients_lock:
            if len(self._clients) >= MAX_CLIENTS:
                now = time.monotonic()
                idle = [c for c in self._clients if not c.in_flight and now - c.idle_since >= EVICT_AFTER_S]
                if not idle:
                    return None
                oldest = min(idle, key=lambda c: c.idle_since)
                self._clients.discard(oldest)
                self.evicted += 1
                _evict(oldest.conn, f"closed: the socket is full and this connection sent no whole request for "
                                    f"{now - oldest.idle_since:.1f} s")
            client = _Client(conn)
            self._clients.add(client)
            return client

    def _leave(self, client: _Client) -> None:
        with self._clients_lock:
            self._clients.discard(client)

    def _client(self, client: _Client) -> None:
        """One client's conversation, in its own thread; whatever it sends ends here, never in the daemon."""
        try:
            with client.conn:
                self._converse(client)
        except OSError as exc:  # a client that vanished, stalled or was evicted: its problem, not the daemon's
            log.info("control client: %s", exc)
        except Exception:  # noqa: BLE001 - a bug met by one request must not take the socket away
            log.exception("control client: unexpected error; the connection is closed, the socket still serves")
        finally:
            self._leave(client)

    def _converse(self, client: _Client) -> None:
        """Request lines, each whole within client_timeout_s of the connect or the last reply, until the client
        hangs up, sends MAX_BAD_LINES refused lines in a row, or sends a line longer than MAX_REQUEST_BYTES."""
        conn, pending, bad = client.conn, b"", 0
        while True:
            line, pending = _read_line(conn, pending, client.idle_since + self.client_timeout_s)
            if line is None:
                return
            if not line.strip():
                continue
            client.in_flight = True
            reply = self._handle(line, lambda: _hung_up(conn))
            conn.sendall(json.dumps(reply).encode() + b"\n")
            client.idle_since, client.in_flight = time.monotonic(), False
            bad = bad + 1 if "cmd" not in reply else 0
            if bad >= MAX_BAD_LINES or len(line) > MAX_REQUEST_BYTES:
                conn.sendall(json.dumps({"ok": False, "reason": f"closed: {bad} refused lines in a row" if bad >=
                                         MAX_BAD_LINES else "closed: a line too long to find the next"}).encode()
                             + b"\n")
                return

    def _handle(self, line: bytes, gone: Callable[[], bool] = lambda: False) -> dict[str, Any]:
        """Check one request line; queue it for the loop and wait for the reply."""
        if len(line) > MAX_REQUEST_BYTES:
            return {"ok": False, "reason": f"request longer than {MAX_REQUEST_BYTES} bytes"}
        if _depth(line) > MAX_REQUEST_DEPTH:
            return {"ok": False, "reason": f"nested deeper than {MAX_REQUEST_DEPTH} levels: send one flat object, "
                                          'e.g. {"cmd": "status"}'}
        try:
            obj = json.loads(line)
        except (ValueError, RecursionError):
            return {"ok": False, "reason": 'not JSON: send one object per line, e.g. {"cmd": "status"}'}
        if not isinstance(obj, dict) or "cmd" not in obj:
            return {"ok": False, "reason": 'expected {"cmd": NAME} with no other key, got ' + json.dumps(obj)[:200]}
        command = obj["cmd"]
        if not isinstance(command, str) or command not in self.commands:
            return {"ok": False, "reason": f"unknown command {json.dumps(command)[:100]}: one of "
                                          + ", ".join(self.commands)}
        wanted = self.arguments.get(command, ())
        if set(obj) != {"cmd", *wanted}:
            keys = "".join(f', "{k}": ...' for k in wanted)
            return {"ok": False, "reason": f'expected {{"cmd": "{command}"{keys}}} with no other key, got '
                                          + json.dumps(obj)[:200]}
        if "name" in wanted and not isinstance(obj["name"], str):
            return {"ok": False, "cmd": command, "reason": f'"name": a parameter name (a string), got '
                                                          f"{json.dumps(obj['name'])[:100]}"}
        request = Request(command, {k: obj[k] for k in wanted})
        self.requests.append(request)
        reply = request.wait(self.reply_timeout_s, gone)
        if reply is None:
            return {"ok": False, "cmd": command,
                    "reason": f"the daemon loop did not take it within {self.reply_timeout_s:g} s (or its client hung "
                              "up): withdrawn, not applied"}
        return reply


def _read_line(conn: socket.socket, pending: bytes, deadline: float) -> tuple[bytes | None, bytes]:
    """The next line from ``conn`` (with its newline; at most MAX_REQUEST_BYTES + 1 bytes: longer is cut there)
    and what came after it; (None, b"") when the client hung up.  TimeoutError at ``deadline`` (monotonic)."""
    while b"\n" not in pending and len(pending) <= MAX_REQUEST_BYTES:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no whole request line within the client timeout")
        conn.settimeout(left)
        chunk = conn.recv(MAX_REQUEST_BYTES + 1 - len(pending))
        if not chunk:
            return None, b""
        pending += chunk
    end = pending.find(b"\n") + 1 or MAX_REQUEST_BYTES + 1
    return pending[:end], pending[end:]


def _hung_up(conn: socket.socket) -> bool:
    """Whether the client closed its end (readable, and a peek finds the end of the stream)."""
    try:
        if not select.select([conn], (), (), 0)[0]:
            return False
        return conn.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True


def _depth(line: bytes) -> int:
    """The deepest nesting of brackets and braces in a line (outside strings: a crude count is enough to refuse
    what json.loads would recurse on)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in line.decode("utf-8", "replace"):
        if in_string:
            escaped, in_string = (False, in_string) if escaped else (ch == "\\", ch != '"')
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def _refuse(conn: socket.socket, reason: str) -> None:
    """Tell a client it is not served, and close (never blocks the accepting thread)."""
    with conn:
        try:
            conn.setblocking(False)
            conn.send(json.dumps({"ok": False, "reason": reason}).encode() + b"\n")
        except OSError:
            pass


def _evict(conn: socket.socket, reason: str) -> None:
    """Tell a client it lost its slot and shut its connection down: its own thread, woken in recv, closes it
    (closing here could let a new connection reuse the descriptor under that thread)."""
    try:
        conn.send(json.dumps({"ok": False, "reason": reason}).encode() + b"\n", socket.MSG_DONTWAIT)
    except OSError:
        pass
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass


def _start_thread(target: Any, name: str) -> threading.Thread:
    """A daemon thread with a small stack: under mlockall(MCL_FUTURE) a thread's whole stack is resident (8 MiB
    by default)."""
    thread = threading.Thread(target=target, name=name, daemon=True)
    previous = threading.stack_size(THREAD_STACK_BYTES)
    try:
        thread.start()
    finally:
        threading.stack_size(previous)
    return thread


def _listen(path: Path) -> socket.socket:
    """A listening AF_UNIX socket at ``path``, mode 0660; a stale socket file replaced, a live one refused."""
    if path.is_symlink() or path.exists():
        if not stat.S_ISSOCK(path.lstat().st_mode):
            raise ControlError(f"control socket {path}: the path exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(path))
        except (ConnectionRefusedError, FileNotFoundError):
            log.warning("control socket %s: replacing a stale socket file (no daemon listens on it)", path)
            path.unlink(missing_ok=True)
        else:
            raise ControlError(f"control socket {path}: another daemon is listening on it "
                               f"(`hil ctl --socket {path} status`); refusing to start a second one")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o777 & ~SOCKET_MODE)  # the file is born 0660, never wider
    try:
        sock.bind(str(path))
        os.chmod(path, SOCKET_MODE)
        sock.listen(LISTEN_BACKLOG)
    except OSError as exc:
        sock.close()
        raise ControlError(f"control socket {path}: cannot create it: {exc.strerror or exc}") from exc
    finally:
        os.umask(old_umask)
    return sock
