"""Operator control in process: the stop ramp, the control socket, and arm/start/stop/estop/reset on a real core.

No bus and no network: the socket is AF_UNIX in tmp_path; the core runs
lock-step against the plant through both codecs (tests/inproc.py), with the
operator's commands applied between frames as the runner does.
"""
from __future__ import annotations

import json
import os
import socket
import stat
import time
import timeit
from collections import deque
from dataclasses import replace

import can
import pytest

from hil.cli.ctl_cmd import request
from hil.codec import Codec
from hil.process_config import load_daemon_config
from hil.daemon.operator_socket import ControlError, ControlServer, Request
from hil.daemon.lifecycle import State
from hil.daemon.operator import ARGUMENTS, COMMANDS
from hil.daemon.runner import BusRunner
from hil.control.reference import StopRamp
from tests.inproc import run_inproc


# ------------------------------------------------------------------ stop ramp
@pytest.mark.parametrize("v0", [0.377, -0.2, 0.0])
def test_stop_ramp_joins_without_a_step_and_comes_to_rest(v0):
    ramp = StopRamp(t0_s=3.0, x0_m=0.05, v0_m_s=v0, duration_s=0.5, lo_m=-0.3, hi_m=0.3)
    assert ramp.sample(3.0) == pytest.approx((0.05, v0))
    assert ramp.rest_m == pytest.approx(0.05 + v0 * 0.25) and ramp.end_s == pytest.approx(3.5)
    assert ramp.sample(3.5) == (ramp.rest_m, 0.0) and ramp.sample(9.0) == (ramp.rest_m, 0.0)
    ts = [3.0 + 0.5 * k / 500 for k in range(501)]
    xs, vs = zip(*(ramp.sample(t) for t in ts))
    assert xs[-1] == pytest.approx(ramp.rest_m, abs=1e-12) and vs[-1] == pytest.approx(0.0, abs=1e-12)
    assert all(abs(b) <= abs(a) + 1e-15 and a * b >= 0 for a, b in zip(vs, vs[1:]))  # fades, never reverses
    accel = [(b - a) / (ts[1] - ts[0]) for a, b in zip(vs, vs[1:])]
    assert max(map(abs, accel), default=0.0) <= 1.5 * abs(v0) / 0.5 + 1e-9
    assert abs(accel[0]) < 0.01 * max(abs(v0), 1e-9) / 0.5 + 1e-9  # deceleration starts from zero


def test_stop_ramp_near_the_bound_is_shortened_to_rest_on_it():
    ramp = StopRamp(t0_s=0.0, x0_m=0.28, v0_m_s=0.135, duration_s=0.5, lo_m=-0.3, hi_m=0.3)
    assert ramp.rest_m == pytest.approx(0.3) and ramp.duration_s == pytest.approx(2 * 0.02 / 0.135)
    assert max(ramp.sample(k * 1e-3)[0] for k in range(600)) <= 0.3 + 1e-12


# ------------------------------------------------------------ control socket
def _serve_one(server: ControlServer, reply: dict) -> None:
    """Play the control loop once: wait for a request, answer it."""
    end = time.monotonic() + 5
    while not server.requests and time.monotonic() < end:
        time.sleep(0.001)
    server.requests.popleft().answer(reply)


def test_socket_is_0660_whatever_the_umask_and_removed_on_close(tmp_path):
    path = tmp_path / "ctl.sock"
    old = os.umask(0)
    try:
        server = ControlServer(path, commands=COMMANDS)
    finally:
        os.umask(old)
    try:
        mode = os.stat(path).st_mode
        assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o660
    finally:
        server.close()
    assert not path.exists()


def test_requests_reach_the_loop_and_replies_come_back(tmp_path):
    import threading

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, arguments=ARGUMENTS)
    try:
        loop = threading.Thread(target=_serve_one, args=(server, {"ok": True, "cmd": "arm", "state": "inactive"}))
        loop.start()
        assert request(str(server.path), "arm") == {"ok": True, "cmd": "arm", "state": "inactive"}
        loop.join()
        with socket.socket(socket.AF_UNIX) as sock:
            sock.connect(str(server.path))
            stream = sock.makefile("rwb")
            for line, expected in ((b"nonsense\n", "not JSON"), (b'{"cmd": "fly"}\n', 'unknown command "fly"'),
                                   (b'{"cmd": "arm", "force": true}\n', 'expected {"cmd": "arm"} with no other key'),
                                   (b'{"cmd": "set", "name": "law.k1_per_s"}\n',
                                    'expected {"cmd": "set", "name": ..., "value": ...} with no other key'),
                                   (b'{"cmd": "get", "name": ["law"]}\n', '"name": a parameter name (a string)'),
                                   (b'{"cmd": ["status"]}\n', 'unknown command ["status"]')):
                stream.write(line)
                stream.flush()
                reply = json.loads(stream.readline())
                assert reply["ok"] is False and expected in reply["reason"], reply
        assert not server.requests  # bad requests never reach the loop
    finally:
        server.close()


def test_a_stale_socket_is_replaced_a_live_one_refused_a_file_kept(tmp_path):
    path = tmp_path / "ctl.sock"
    dead = socket.socket(socket.AF_UNIX)
    dead.bind(str(path))
    dead.close()  # the file stays, nobody listens: a daemon that died
    server = ControlServer(path, commands=COMMANDS)
    try:
        with pytest.raises(ControlError, match="another daemon is listening"):
            ControlServer(path, commands=COMMANDS)
        assert path.exists()  # the live one's socket untouched
    finally:
        server.close()
    plain = tmp_path / "notes.txt"
    plain.write_text("keep me")
    with pytest.raises(ControlError, match="not a socket"):
        ControlServer(plain, commands=COMMANDS)
    assert plain.read_text() == "keep me"


def test_unanswered_requests_are_refused_on_close(tmp_path):
    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, reply_timeout_s=5.0)
    import threading

    replies = []
    client = threading.Thread(target=lambda: replies.append(request(str(server.path), "start")))
    client.start()
    end = time.monotonic() + 5
    while not server.requests and time.monotonic() < end:
        time.sleep(0.001)
    server.close()
    client.join(5)
    assert replies == [{"ok": False, "reason": "the daemon is shutting down"}]


def _ask(path, line: bytes, timeout_s: float = 5.0) -> dict:
    with socket.socket(socket.AF_UNIX) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(path))
        stream = sock.makefile("rwb")
        stream.write(line)
        stream.flush()
        return json.loads(stream.readline())


def test_a_deeply_nested_line_is_refused_and_the_socket_still_serves(tmp_path):
    """1000 brackets inside the size limit raised RecursionError in the socket thread and killed it: e-stop over
    hil ctl was gone for the rest of the run."""
    import threading

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS)
    try:
        reply = _ask(server.path, b"[" * 1000 + b"\n")
        assert reply["ok"] is False and "nested deeper than" in reply["reason"], reply
        loop = threading.Thread(target=_serve_one, args=(server, {"ok": True, "cmd": "estop"}))
        loop.start()
        assert _ask(server.path, b'{"cmd": "estop"}\n') == {"ok": True, "cmd": "estop"}
        loop.join()
    finally:
        server.close()


def test_a_slow_client_costs_only_itself(tmp_path):
    """A client that sends half a request and then waits held the only serving thread: every other command,
    e-stop too, waited behind it (up to the 10 s client timeout, and again for each dribbled byte)."""
    import threading

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, client_timeout_s=30.0)
    slow = socket.socket(socket.AF_UNIX)
    try:
        slow.connect(str(server.path))
        slow.sendall(b'{"cmd": "sta')  # and nothing more
        loop = threading.Thread(target=_serve_one, args=(server, {"ok": True, "cmd": "estop"}))
        loop.start()
        t0 = time.monotonic()
        assert _ask(server.path, b'{"cmd": "estop"}\n', timeout_s=5.0) == {"ok": True, "cmd": "estop"}
        assert time.monotonic() - t0 < 5.0
        loop.join()
    finally:
        slow.close()
        server.close()


def test_a_request_whose_client_stopped_waiting_is_never_applied(tmp_path):
    """`hil ctl estop` timed out, and the e-stop was applied 11.5 s later (`start`: 21 s later, nobody asking).
    Now a request the loop has not taken when its wait ends is withdrawn, and the loop drops it."""
    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, reply_timeout_s=0.2)
    try:
        reply = _ask(server.path, b'{"cmd": "start"}\n')
        assert reply["ok"] is False and "withdrawn, not applied" in reply["reason"], reply
        assert len(server.requests) == 1 and server.requests.popleft().take() is False  # the loop's check
    finally:
        server.close()


def test_a_request_whose_client_hung_up_is_withdrawn_at_once(tmp_path):
    """A client with a shorter patience than the daemon's reply timeout (`hil ctl --timeout 1`): when it hangs up,
    its request is withdrawn then, not applied at the daemon's timeout or later."""
    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, reply_timeout_s=30.0)
    try:
        with socket.socket(socket.AF_UNIX) as sock:
            sock.connect(str(server.path))
            sock.sendall(b'{"cmd": "estop"}\n')
            end = time.monotonic() + 5
            while not server.requests and time.monotonic() < end:
                time.sleep(0.001)
        req = server.requests[0]       # the client is gone; nobody serves the queue
        end = time.monotonic() + 5
        while time.monotonic() < end and not req.withdrawn:
            time.sleep(0.01)
        assert req.withdrawn and req.take() is False   # long before the 30 s reply timeout
    finally:
        server.close()


def test_a_request_the_loop_took_is_not_withdrawn():
    """The other side of the hand-over: once the loop has taken a request, the end of its client's wait does not
    withdraw it, and the loop's reply is what a waiter gets."""
    req = Request("arm")
    assert req.take() is True
    assert req.wait(0.0) is None     # nothing written yet
    assert req.take() is True        # still the loop's: not withdrawn
    req.answer({"ok": True, "cmd": "arm"})
    assert req.wait(0.0) == {"ok": True, "cmd": "arm"}


def test_a_full_socket_gives_the_newcomer_the_slot_of_the_longest_idle_client(tmp_path):
    """16 idle or dribbling clients held every slot for good (a byte every few seconds restarted the per-read
    timeout) and each e-stop after them was refused "busy" (hil bench operator-socket: 0 of 50 answered beside
    200 hostile clients).  Now the newcomer takes the slot of the client idle longest, which is told so."""
    import threading

    from hil.daemon.operator_socket import EVICT_AFTER_S, MAX_CLIENTS

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, client_timeout_s=30.0)
    idle = []
    try:
        for i in range(MAX_CLIENTS):
            s = socket.socket(socket.AF_UNIX)
            s.connect(str(server.path))
            s.sendall(b'{"cmd": "st' if i % 2 else b"")  # half of them dribbling
            idle.append(s)
        time.sleep(EVICT_AFTER_S + 0.2)  # all of them accepted, and idle long enough to give way
        loop = threading.Thread(target=_serve_one, args=(server, {"ok": True, "cmd": "estop"}))
        loop.start()
        assert request(str(server.path), "estop") == {"ok": True, "cmd": "estop"}
        loop.join()
        assert server.evicted == 1
        idle[0].settimeout(2.0)
        told = json.loads(idle[0].makefile("rb").readline())  # the first connected: the longest idle
        assert told["ok"] is False and told["reason"].startswith("closed: the socket is full"), told
    finally:
        for s in idle:
            s.close()
        server.close()


def test_clients_beyond_the_limit_with_requests_in_flight_are_told_so_at_once(tmp_path):
    from hil.daemon.operator_socket import MAX_CLIENTS

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, client_timeout_s=30.0, reply_timeout_s=30.0)
    busy = []
    try:
        for _ in range(MAX_CLIENTS):  # each waits for a reply nobody writes: in flight, not to be evicted
            s = socket.socket(socket.AF_UNIX)
            s.connect(str(server.path))
            s.sendall(b'{"cmd": "status"}\n')
            busy.append(s)
        end = time.monotonic() + 5
        while len(server.requests) < MAX_CLIENTS and time.monotonic() < end:
            time.sleep(0.01)
        reply = request(str(server.path), "status")  # hil ctl's client: it reads the refusal even after EPIPE
        assert reply["ok"] is False and reply["reason"].startswith(f"busy: {MAX_CLIENTS} clients"), reply
    finally:
        for s in busy:
            s.close()
        server.close()


def test_a_dribbling_client_is_closed_at_its_line_deadline_and_a_flood_after_its_bad_lines(tmp_path):
    from hil.daemon.operator_socket import MAX_BAD_LINES

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, client_timeout_s=0.5)
    try:
        with socket.socket(socket.AF_UNIX) as drip:
            drip.connect(str(server.path))
            t0 = time.monotonic()
            for byte in b'{"c':  # one byte every 0.1 s: each read in time, the line not
                drip.sendall(bytes([byte]))
                time.sleep(0.1)
            drip.settimeout(5.0)
            assert drip.recv(100) == b"" and time.monotonic() - t0 < 1.5  # closed at 0.5 s, not kept alive
        with socket.socket(socket.AF_UNIX) as flood:
            flood.connect(str(server.path))
            flood.sendall(b"garbage\n" * (MAX_BAD_LINES + 5))
            flood.settimeout(5.0)
            lines = flood.makefile("rb").read().splitlines()
            assert len(lines) == MAX_BAD_LINES + 1 and b"refused lines in a row" in lines[-1], lines[-2:]
    finally:
        server.close()


def test_the_loops_check_of_an_empty_queue_costs_well_under_a_microsecond():
    """The per-iteration cost the control socket adds to the loop (docs/performance.md)."""
    requests = deque()
    n = 200_000
    per_check_s = min(timeit.repeat("if requests: pass", globals={"requests": requests}, number=n, repeat=5)) / n
    assert per_check_s < 1e-6, per_check_s


# --------------------------------------------------- operator on a real core
@pytest.fixture(scope="module")
def operator_cfg():
    cfg = load_daemon_config()
    return replace(cfg, daemon=replace(cfg.daemon, auto_start=False))


def _session(cfg, sim_config, script, steps):
    """Run the core lock-step against the plant; ``script[k]`` names commands served before instant k.

    They go through the runner's own ``_serve`` (as from the socket), on a virtual bus a watcher reads.
    """
    channel = {"interface": "virtual", "channel": f"operator-{id(script)}"}
    watcher = can.Bus(**channel)
    served = {}
    replies = []

    def before(core, k):
        if "runner" not in served:
            served["runner"] = BusRunner(core, can.Bus(**channel))
        frames = []
        served.setdefault("records", {})[k] = len(core.xd_m)  # active steps so far
        for cmd in script.get(k, ()):
            request = Request(cmd)
            served["runner"]._serve(request, k * cfg.controller.period_s)
            replies.append((k, request.reply))
            served.setdefault("sent", {})[k, cmd] = sent = _drain(watcher)
            frames += sent
        return frames

    core, commands = run_inproc(cfg, sim_config[1], duration_s=1e9, max_steps=steps, before=before)
    served["runner"].bus.shutdown()
    watcher.shutdown()
    return core, commands, replies, served


def _drain(bus):
    frames = []
    while (msg := bus.recv(timeout=0)) is not None:
        frames.append(msg)
    return frames


def test_operator_session_on_a_real_core(operator_cfg, sim_config):
    period = operator_cfg.controller.period_s
    script = {5: ["start"], 30: ["arm"], 31: ["start"], 3000: ["stop"], 3100: ["stop", "status"],
              4000: ["status", "arm", "start"], 4500: ["estop", "start", "arm", "reset", "reset"]}
    core, commands, replies, served = _session(operator_cfg, sim_config, script, 4600)
    sent, first_phase = served["sent"], served["records"][4000]
    by = {(k, r["cmd"]): r for k, r in replies}
    assert by[5, "start"]["ok"] is False and by[5, "start"]["reason"] == "not armed: run `hil ctl arm` first"
    assert by[30, "arm"]["ok"] and by[31, "start"]["ok"] and by[31, "start"]["state"] == "active"
    stop = by[3000, "stop"]
    assert stop["ok"] and stop["state"] == "active" and "stopping" in stop["message"]
    assert by[3100, "stop"]["message"].startswith("already stopping")
    assert by[3100, "status"]["stopping"]["at_rest_in_s"] > 0
    # the stop ramp: reference continuous, at rest after stop_ramp_s, then inactive and disarmed with zero command
    ramp_steps = round(operator_cfg.daemon.stop_ramp_s / period)
    rest = by[3100, "status"]["stopping"]["rest_mm"] / 1e3
    stopping_from = served["records"][3000]
    after = core.xd_m[stopping_from - 1:first_phase]
    assert max(abs(b - a) for a, b in zip(after, after[1:])) < 0.4 * period  # no jump (|dx_d/dt| <= 0.377 m/s)
    assert first_phase - stopping_from == ramp_steps  # at rest after stop_ramp_s, then no more active steps
    assert after[-1] == pytest.approx(rest, abs=1e-6)  # status rounds to 1 um
    assert abs(after[-1] - after[-2]) / period < 1e-4  # came to rest: dx_d/dt below 0.1 mm/s
    assert abs(core.x_m[first_phase - 1] - rest) < 0.5e-3  # the cylinder followed it to rest
    status = by[4000, "status"]
    assert status["state"] == "inactive" and status["armed"] is False and status["enabled"] is False
    assert status["command_V"] == 0.0 and abs(status["position_mm"] - rest * 1e3) < 0.5
    # restart, then estop: fault with zero command at once; start refused naming the fault; reset
    assert by[4000, "start"]["ok"] and by[4000, "start"]["state"] == "active"
    estop = by[4500, "estop"]
    assert estop["ok"] and estop["state"] == "fault" and estop["fault"] == "operator_estop"
    (zero,) = sent[4500, "estop"]  # sent at once by the loop, not at the next sample
    _, sig = Codec(operator_cfg.dbc_path, e2e={"ValveCommand": False}).decode(zero)
    assert sig["SpoolCommand"] == 0 and sig["Enable"] == 0
    assert sent[31, "start"] == [] and sent[3000, "stop"] == []  # the others change no frame by themselves
    refused = by[4500, "start"]
    assert not refused["ok"] and "in fault operator_estop" in refused["reason"] and "hil ctl reset" in refused["reason"]
    assert not by[4500, "arm"]["ok"]
    resets = [r for k, r in replies if r["cmd"] == "reset"]
    assert resets[0]["ok"] and resets[0]["state"] == "inactive" and not resets[0]["armed"]
    assert not resets[1]["ok"] and resets[1]["reason"] == "not in fault (inactive): nothing to reset"
    assert core.state is State.INACTIVE and not core.lifecycle.commanding
    # every command from the estop on is zero and disabled
    decode = Codec(operator_cfg.dbc_path, e2e={"ValveCommand": False})
    tail = [decode.decode(can.Message(arbitration_id=0x100, data=p, is_extended_id=False))[1] for p in commands[4500:]]
    assert tail and all(s["SpoolCommand"] == 0 and s["Enable"] == 0 for s in tail)


def test_no_auto_restart_after_an_operator_stop(sim_config):
    """auto_start (the demo default) starts once; after an operator stop the daemon stays inactive."""
    cfg = load_daemon_config()
    core, _, replies, _ = _session(cfg, sim_config, {1500: ["stop"]}, 3000)
    assert replies[0][1]["ok"] and core.state is State.INACTIVE
    assert core.samples_active * cfg.controller.period_s < 2.0  # started once (frame 20), stopped, never again


def test_a_socket_path_beyond_the_af_unix_limit_is_refused_naming_the_key(tmp_path, capsys):
    import yaml

    from hil.cli.main import main
    from hil.resources import DEFAULT_DAEMON_CONFIG
    from hil.schema import ConfigError

    long_path = "/run/" + "x" * 120 + ".sock"
    data = yaml.safe_load(DEFAULT_DAEMON_CONFIG.read_text())
    data["dbc"] = str((DEFAULT_DAEMON_CONFIG.parent / data["dbc"]).resolve())
    data["daemon"]["control_socket"] = long_path
    (tmp_path / "daemon.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"daemon\.control_socket: expected a path of at most 107 bytes"):
        load_daemon_config(tmp_path / "daemon.yaml")
    assert main(["run", "--control-socket", long_path]) == 2
    assert "--control-socket: expected a path of at most 107 bytes" in capsys.readouterr().err


def test_fuzz_the_request_parser_never_raises(tmp_path):
    """Whatever a line holds (bytes, JSON of any shape, deep nesting, huge numbers), the parser answers with one
    JSON-able refusal, or queues a known command; it never raises into the client thread."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    server = ControlServer(tmp_path / "ctl.sock", commands=COMMANDS, reply_timeout_s=0.0)
    json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(),
                               lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner, max_size=4),
                               max_leaves=40)
    lines = (st.binary(max_size=5000)
             | json_values.map(lambda v: json.dumps(v).encode())
             | st.sampled_from(COMMANDS + ("fly", "")).map(lambda c: json.dumps({"cmd": c}).encode())
             | st.integers(1, 3000).map(lambda n: b"[" * n + b"]" * n))

    @settings(max_examples=400, deadline=None)
    @given(lines)
    def check(line):
        reply = server._handle(line + b"\n")
        json.dumps(reply)  # answerable
        assert reply["ok"] is False and isinstance(reply["reason"], str)
        server.requests.clear()

    try:
        check()
    finally:
        server.close()
