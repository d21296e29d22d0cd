"""`hil doctor`: the verdict on synthetic lateness, the machine-fact parsers, the round trip's counting, the JSON
of short real runs.

No assert on a measured time (the machine is noisy): shapes, counts and logic only.
The real runs use udp_multicast, so the module runs inside a private network namespace.
"""
from __future__ import annotations

import json
import math
import threading
from types import SimpleNamespace

import can
import pytest

from hil.tools import doctor
from hil.tools import round_trip
from hil.tools import machine
from hil.transport.bus import open_bus, resolve_profile
from hil.config import RealtimeConfig
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from tests.procs import hil, require_private_netns

pytestmark = pytest.mark.netns

PERIOD_S = 0.001
STALE = doctor.Bound("daemon.stale_timeout_s", 0.005)
VALVE = doctor.Bound(doctor.VALVE_BOUND_NAME, 0.02)  # a rig amplifier's
#: a machine as unlike a rig computer as this one: no RT kernel, nothing isolated, a VM
PLAIN = {"kernel_release": "6.8.0", "kernel_version": "#1 SMP PREEMPT_DYNAMIC", "preempt_rt": False,
         "isolcpus": None, "nohz_full": None, "cpus": 2, "virtualised": True}
RT_ISOLATED = {**PLAIN, "kernel_version": "#1 SMP PREEMPT_RT", "preempt_rt": True, "isolcpus": "1",
               "nohz_full": "1", "virtualised": False}
GRANTED = {"sched_fifo": 80, "mlockall": True, "cpu_affinity": None, "gc_frozen": True}


def lateness(samples_ms: list[float], bounds=(STALE, VALVE)) -> dict:
    """The figures of one synthetic run: a wake-up every period, late by each sample."""
    recorder = doctor.LatenessRecorder(bounds, PERIOD_S)
    for k, late_ms in enumerate(samples_ms):
        recorder.record(late_ms * 1e-3, k * PERIOD_S)
    return recorder.figures(len(samples_ms) * PERIOD_S)


def quiet(n: int = 10_000) -> list[float]:
    """n wake-ups between 0.03 and 0.3 ms late."""
    return [0.03 + 0.27 * ((k * 7919) % 1000) / 1000 for k in range(n)]


def test_one_7_ms_stall_against_a_5_ms_bound_cannot_hold_and_suggests_a_longer_timeout():
    samples = quiet()
    samples[4321] = 7.0
    figures = lateness(samples)
    verdict = doctor.assess(figures, PLAIN, GRANTED, RealtimeConfig())
    assert not verdict["can_hold"]
    assert [b["count"] for b in figures["late_beyond"]] == [1, 0]
    assert figures["late_beyond"][0]["per_min"] == pytest.approx(60.0 / 10.0)
    assert figures["late_events"] == [{"t_s": 4.321, "late_ms": 7.0}]
    assert len(verdict["reasons"]) == 1 and "daemon.stale_timeout_s" in verdict["reasons"][0]
    assert verdict["suggested_stale_timeout_s"] == 0.014  # 2 x 7 ms, rounded up to the ms
    needs = "\n".join(verdict["needs"])
    assert "daemon.stale_timeout_s: 0.014" in needs
    assert "PREEMPT_RT" in needs and "isolcpus=1" in needs and "cpu_affinity: [1]" in needs
    assert "not a VM" in needs and "--lockstep" in needs
    assert "no timeout in our config" not in needs  # 14 ms is inside the amplifier's 20 ms


def test_all_below_the_bounds_can_hold():
    figures = lateness(quiet())
    verdict = doctor.assess(figures, PLAIN, GRANTED, RealtimeConfig())
    assert verdict["can_hold"]
    assert verdict["reasons"] == [] and verdict["needs"] == []
    assert verdict["suggested_stale_timeout_s"] is None
    assert [b["count"] for b in figures["late_beyond"]] == [0, 0] and figures["late_events"] == []
    assert any("not a PREEMPT_RT kernel" in note for note in verdict["notes"])


def test_a_stall_beyond_the_valve_timeout_is_beyond_any_timeout_of_ours():
    samples = quiet(1000)
    samples[10] = 25.0
    figures = lateness(samples)
    verdict = doctor.assess(figures, PLAIN, GRANTED, RealtimeConfig())
    assert not verdict["can_hold"] and len(verdict["reasons"]) == 2
    assert [b["count"] for b in figures["late_beyond"]] == [1, 1]
    assert figures["periods_missed"] == 25
    assert verdict["suggested_stale_timeout_s"] == 0.05
    assert any("no timeout in our config" in need for need in verdict["needs"])


def test_an_rt_machine_with_the_daemon_on_an_isolated_cpu_needs_neither():
    samples = quiet(1000)
    samples[500] = 6.0
    verdict = doctor.assess(lateness(samples), RT_ISOLATED, GRANTED, RealtimeConfig(cpu_affinity=(1,)))
    needs = "\n".join(verdict["needs"])
    assert not verdict["can_hold"]
    assert "PREEMPT_RT" not in needs and "isolcpus" not in needs and "not a VM" not in needs
    assert "daemon.stale_timeout_s: 0.012" in needs


def test_refused_real_time_settings_are_needs():
    samples = quiet(1000)
    samples[1] = 9.0
    refused = {"sched_fifo": False, "mlockall": False, "cpu_affinity": None, "gc_frozen": True}
    needs = "\n".join(doctor.assess(lateness(samples), PLAIN, refused, RealtimeConfig())["needs"])
    assert "SCHED_FIFO (refused here)" in needs and "LimitMEMLOCK" in needs


def test_the_stale_and_stall_bounds_and_the_valve_timeout_count():
    with_stall = SimpleNamespace(stale_timeout_s=0.005, stall_timeout_s=0.01, valve_command_timeout_s=0.02)
    bounds = doctor.bounds_of(with_stall)
    assert [(b.name, b.bound_s) for b in bounds] == [("daemon.stale_timeout_s", 0.005),
                                                     ("daemon.stall_timeout_s", 0.01),
                                                     (doctor.VALVE_BOUND_NAME, 0.02)]
    samples = quiet(1000)
    samples[3] = 12.0
    figures = lateness(samples, bounds)
    verdict = doctor.assess(figures, PLAIN, GRANTED, RealtimeConfig())
    assert [b["count"] for b in figures["late_beyond"]] == [1, 1, 0]
    assert "daemon.stale_timeout_s: 0.024, daemon.stall_timeout_s: 0.024" in "\n".join(verdict["needs"])


def test_no_wake_up_measured_is_no_verdict():
    verdict = doctor.assess(lateness([]), PLAIN, GRANTED, RealtimeConfig())
    assert not verdict["can_hold"] and verdict["needs"] == [] and "no wake-up" in verdict["reasons"][0]


def test_late_periods_are_missed_and_skipped():
    recorder = doctor.LatenessRecorder([STALE], PERIOD_S)
    assert recorder.record(0.0035, 0.0) == 3
    assert recorder.record(0.0002, 0.005) == 0
    assert recorder.periods_missed == 3 and recorder.histogram.n == 2


def test_projected_rate():
    assert doctor.rate_upper_per_min(0, 60.0) == pytest.approx(-math.log(0.05), rel=1e-3)  # rule of three
    uppers = [doctor.rate_upper_per_min(k, 60.0) for k in (0, 1, 5, 50, 2000)]
    assert uppers == sorted(uppers) and all(u > k for u, k in zip(uppers, (0, 1, 5, 50, 2000)))
    assert doctor.rate_per_min(3, 30.0) == 6.0
    assert doctor.poisson_cdf(2000, 2000.0) == pytest.approx(0.5, abs=0.01)


def test_machine_fact_parsers():
    assert machine.is_preempt_rt("#1 SMP PREEMPT_RT Tue", None)
    assert machine.is_preempt_rt("#1 SMP PREEMPT_DYNAMIC", "1\n")
    assert not machine.is_preempt_rt("#1 SMP PREEMPT_DYNAMIC", None)
    cmdline = "quiet isolcpus=domain,managed_irq,1,3-4 nohz_full=1 -- isolcpus=7"
    assert machine.cmdline_value(cmdline, "isolcpus") == "domain,managed_irq,1,3-4"
    assert machine.cmdline_value("quiet -- nohz_full=1", "nohz_full") is None  # init's arguments
    assert machine.cpu_list("domain,managed_irq,1,3-4") == {1, 3, 4} and machine.cpu_list(None) == set()
    assert machine.cpu_flags("processor : 0\nflags : fpu sse hypervisor\n") == {"fpu", "sse", "hypervisor"}
    assert machine.is_virtualised(None, {"hypervisor"}) and machine.is_virtualised("KVM", set())
    assert not machine.is_virtualised("PowerEdge R640", {"fpu"})
    facts = machine.machine_facts()
    assert isinstance(facts["preempt_rt"], bool) and facts["cpus"] >= 1


def test_the_virtual_profile_has_no_round_trip():
    assert "cannot cross processes" in round_trip.round_trip_skip_reason({"interface": "virtual", "channel": "x"})
    assert round_trip.round_trip_skip_reason(resolve_profile("udp_multicast", "test")) is None


def test_round_trip_counts_every_ping_sent_as_echoed_or_lost():
    """Over python-can's virtual bus with an echo thread that drops every 5th ping."""
    profile = {"interface": "virtual", "channel": "doctor-test"}
    far = open_bus(profile, [(round_trip.PING_ID, False)])
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            msg = far.recv(timeout=0.02)
            if msg is not None and int.from_bytes(msg.data[:4], "little") % 5:
                far.send(can.Message(arbitration_id=round_trip.ECHO_ID, is_extended_id=False, data=msg.data))

    thread = threading.Thread(target=echo, daemon=True)
    thread.start()
    near = open_bus(profile, [(round_trip.ECHO_ID, False)])
    try:
        result = round_trip.ping(near, PERIOD_S, 50)
    finally:
        stop.set()
        thread.join()
        near.shutdown()
        far.shutdown()
    assert result["pings_sent"] == 50 == result["echoed"] + result["lost"]
    assert result["lost"] == 10 and result["stray"] == 0 and result["send_errors"] == 0
    assert set(result["round_trip_us"]) == {"p50", "p99", "p99.9", "max", "mean"}


def _strict(text: str) -> dict:
    def refuse(constant: str) -> None:
        raise ValueError(f"not strict JSON: {constant}")
    lines = [line for line in text.splitlines() if line.strip()]
    assert len(lines) == 1, text
    return json.loads(lines[0], parse_constant=refuse)


def test_a_short_real_run_on_udp_multicast_json():
    require_private_netns()
    proc = hil("doctor", "--duration", "1", "--pings", "200", "--json", timeout=120)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    r = _strict(proc.stdout)
    assert {"config", "bus", "machine", "realtime", "measured_s", "period_s", "wakeups", "periods_missed",
            "lateness_us", "late_beyond", "late_events", "round_trip", "verdict", "exit_status"} <= set(r)
    assert r["exit_status"] == proc.returncode and r["verdict"]["can_hold"] == (proc.returncode == 0)
    assert set(r["lateness_us"]) == {"p50", "p99", "p99.9", "max", "mean"}
    assert r["wakeups"] > 0 and r["wakeups"] + r["periods_missed"] >= 999  # every deadline woke or was skipped
    assert [b["name"] for b in r["late_beyond"]][0] == "daemon.stale_timeout_s"
    assert r["late_beyond"][-1] == {**r["late_beyond"][-1], "name": doctor.VALVE_BOUND_NAME, "bound_s": 0.1}
    assert {"preempt_rt", "isolcpus", "nohz_full", "cpus", "virtualised"} <= set(r["machine"])
    assert {"sched_fifo", "mlockall", "cpu_affinity", "gc_frozen"} <= set(r["realtime"])
    rt = r["round_trip"]
    assert rt["measured"] and rt["pings_sent"] == 200 == rt["echoed"] + rt["lost"]
    assert rt["echo_process"]["received"] <= rt["pings_sent"] and rt["echo_process"]["exit_status"] == 0
    assert set(r["verdict"]) == {"can_hold", "reasons", "needs", "notes", "suggested_stale_timeout_s"}


def test_on_the_virtual_profile_the_text_report_says_why_there_is_no_round_trip(tmp_path):
    proc = hil("doctor", "--duration", "0.3", "--bus", "virtual", "--plot", str(tmp_path / "lateness.png"),
               timeout=120)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    out = proc.stdout
    assert "round trip  skipped: the virtual profile" in out and "cannot cross processes" in out
    stale_ms = load_daemon_config(DEFAULT_DAEMON_CONFIG).daemon.stale_timeout_s * 1e3
    assert "wake-up lateness [us]" in out and f"daemon.stale_timeout_s {stale_ms:g} ms" in out
    assert ("CAN hold" in out) == (proc.returncode == 0) and "verdict" in out
    assert (tmp_path / "lateness.png").stat().st_size > 0


def test_help_has_examples():
    proc = hil("doctor", "--help", timeout=60)
    assert proc.returncode == 0 and "examples:" in proc.stdout and "--duration" in proc.stdout
