"""`hil bench`: the pure parts (bus load arithmetic, percentiles, loop-timing histogram), the in-process
figures on tiny samples, and the JSON shape of a run whose bus part is stubbed.

No timing is asserted anywhere here: timings are figures to read, not to pass.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hil.tools.bench import inprocess as bench

from hil.tools.bench import bus_runs as bench_bus

from hil.tools.bench import busload as bench_busload

from hil.tools.bench import codec as bench_codec

from hil.tools.bench import report as bench_report
from hil.cli.main import build_parser
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.daemon.runner import LoopTiming
from hil.tools.experiment import PairResult, PairSpec

DBC = Path(__file__).resolve().parent.parent / "dbc" / "vccs.dbc"


# ---------------------------------------------------------------- bus load

def test_frame_bits_match_a_hand_calculation():
    # 11-bit ID, 8 data bytes: SOF..CRC = 34 + 64 = 98 bits may be stuffed, at worst floor(97/4) = 24 stuff bits;
    # plus CRC delimiter, ACK slot and delimiter, 7 bits EOF, 3 bits interframe space = 13
    assert bench_busload.frame_bits(8) == 98 + 24 + 13 == 135
    assert bench_busload.frame_bits(8, stuffing=False) == 111 == 47 + 8 * 8
    assert bench_busload.frame_bits(0) == 34 + 13 + 8 == 55
    assert bench_busload.frame_bits(8, extended=True) == 54 + 64 + 13 + 29 == 160
    with pytest.raises(ValueError):
        bench_busload.frame_bits(9)


def test_can_fd_frame_bits_by_hand():
    # 11-bit ID, 16 bytes: arbitration 17 + 4 stuff + ACK..IFS 12 at the nominal rate; ESI+DLC 5 + 128 data + 33
    # stuff + stuff count 4 + CRC-17 + 6 fixed stuff bits + delimiter at the data rate
    assert bench_busload.fd_frame_bits(16) == (17 + 4 + 12, 5 + 128 + 33 + 4 + 17 + 6 + 1) == (33, 194)
    assert bench_busload.fd_frame_bits(64)[1] == 5 + 512 + (17 + 5 + 512 - 1) // 4 - 4 + 4 + 21 + 7 + 1
    with pytest.raises(ValueError, match="CAN FD carries"):
        bench_busload.fd_frame_bits(10)


def test_one_can_fd_sensor_frame_cuts_the_bus_load():
    """dbc/vccs_fd.dbc's SensorFrame (16 bytes at 1 kHz) for vccs.dbc's two 8-byte frames: at 1 / 2 Mbit/s the
    bus is 29.2 % busy, against 43.2 % at 1 Mbit/s classical."""
    load = bench_busload.bus_load(bench_busload.cyclic_frames(DBC.parent / "vccs_fd.dbc"), loop_period_ms=1.0)
    classic = 2 * 135  # ValveCommand every 1 ms; ValveStatus and ControllerStatus every 10 ms
    busy = (33 / 1e6 + 194 / 2e6 + 135 / 1e6) * 1000 + classic / 1e6 * 100
    assert load["1000000/2000000"]["load_pct"] == pytest.approx(100 * busy) == pytest.approx(29.2, abs=0.05)
    assert load["1000000/5000000"]["load_pct"] < load["1000000/2000000"]["load_pct"] < 43.2
    assert "ISO 11898-1" in load["source"]


def test_bench_bus_load_command_prints_both_shipped_dbcs(capsys):
    from hil.cli.main import main
    assert main(["bench", "bus-load"]) == 0
    out = capsys.readouterr().out
    assert "vccs.dbc: 1000 Hz loop" in out and "at 1000 kbit/s" in out and " 43.2 %" in out
    assert "vccs_fd.dbc: 1000 Hz loop" in out and "at 1000 kbit/s / 2000 kbit/s" in out and " 29.2 %" in out
    assert main(["bench", "bus-load", "--dbc", "missing.dbc"]) == 2
    assert main(["bench", "bus-load", "--bitrate", "500000", "--data-bitrate", "4000000"]) == 0
    out = capsys.readouterr().out
    assert "at 500 kbit/s / 4000 kbit/s" in out and "at 1000 kbit/s" not in out


def test_bus_load_of_the_dbc_by_hand():
    frames = bench_busload.cyclic_frames(DBC)
    assert {f["name"]: f["cycle_ms"] for f in frames} == {
        "ValveCommand": 1, "EncoderPosition": 1, "CylinderPressures": 1, "ValveStatus": 10, "ControllerStatus": 10}
    load = bench_busload.bus_load(frames, loop_period_ms=1.0)
    # three 135-bit frames every 1 ms and two every 10 ms
    bps = 3 * 135 * 1000 + 2 * 135 * 100
    assert load["bits_per_s"] == pytest.approx(bps) == pytest.approx(432_000)
    assert load["500000"]["load_pct"] == pytest.approx(100 * bps / 500_000)      # 86.4 %
    assert load["1000000"]["load_pct"] == pytest.approx(43.2)
    # the 1 ms frames scale with the loop rate f, the 10 ms ones stay: 405 f + 27000 = bitrate
    assert load["500000"]["max_loop_rate_Hz"] == pytest.approx((500_000 - 27_000) / 405)
    assert load["1000000"]["max_loop_rate_Hz"] == pytest.approx((1_000_000 - 27_000) / 405)
    half = bench_busload.bus_load(frames, loop_period_ms=1.0, max_load=0.5)
    assert half["500000"]["max_loop_rate_Hz"] == pytest.approx((250_000 - 27_000) / 405)
    assert "Davis" in load["source"]


# ------------------------------------------------------------- statistics

def test_percentile_nearest_rank():
    assert bench.percentile([3.0, 1.0, 2.0], 50) == 2.0
    assert bench.percentile([5.0, 1.0], 0) == 1.0 and bench.percentile([5.0, 1.0], 100) == 5.0
    samples = [float(i) for i in range(1, 1001)]
    assert bench.percentile(samples, 99) == 990.0
    assert math.isnan(bench.percentile([], 50))


def test_loop_timing_histogram():
    t = LoopTiming(period_s=0.001, max_us=100)
    for us in [10.4] * 98 + [50.5, 250.0]:   # the last one beyond the histogram
        t.record(us * 1e-6)
    s = t.summary(deadline_misses=1)
    assert s["wakeups"] == 100 and s["deadlines"] == 101 and s["deadline_misses"] == 1
    assert s["deadline_miss_pct"] == pytest.approx(100 / 101)
    assert s["jitter_us"]["p50"] == 10.0 and s["jitter_us"]["p99"] == 50.0
    assert s["jitter_us"]["p99.9"] == s["jitter_us"]["max"] == pytest.approx(250.0)   # overflow: the maximum
    assert len(t.hist) == 101                                                          # preallocated, fixed
    assert math.isnan(LoopTiming(0.001).summary(0)["jitter_us"]["p99"])


# ----------------------------------------------------------- in-process parts

def test_codec_bench_shape():
    out = bench_codec.codec_us(DBC, batches=2)
    assert set(out) == set(bench_codec.HOT_MESSAGES)
    for ops in out.values():
        for op in ("encode", "decode"):
            fig = ops[op]
            assert fig["hil"] > 0 and fig["cantools"] > 0
            assert fig["ratio"] == pytest.approx(fig["hil"] / fig["cantools"])


def test_in_process_figures_shape(sim_config):
    steps = bench.controller_step_us(*sim_config, steps=50)
    assert set(steps) == {"pid", "rc", "ardsc"} and all(f["n"] == 50 for f in steps.values())
    from plant_emulator.config import load_emulator_config
    free = bench.plant_real_time_factor(load_emulator_config(DEFAULT_EMULATOR_CONFIG), duration_s=0.05)
    assert free["simulated_s"] == pytest.approx(0.05) and free["real_time_factor"] > 0
    off = bench.offline_steps_per_s(*sim_config, duration_s=0.05)
    assert off["steps"] == 50 and off["steps_per_s"] > 0
    core = bench.daemon_core_step_us(load_daemon_config(DEFAULT_DAEMON_CONFIG), sim_config[1], steps=20)
    assert core["n"] == 20 and core["encoder_to_command"]["median"] > 0 and core["pressures"]["p99"] > 0
    m = bench.machine()
    assert {"cpu", "cores", "kernel", "python", "sched_fifo_allowed"} <= set(m)


def test_derived_config_changes_only_trigger_and_realtime(tmp_path):
    path = bench_bus.derived_config(DEFAULT_DAEMON_CONFIG, tmp_path / "d.yaml", trigger="timer",
                                    realtime=bench_bus.REALTIME_OFF)
    base, cfg = load_daemon_config(DEFAULT_DAEMON_CONFIG), load_daemon_config(path)
    assert cfg.daemon.trigger == "timer"
    assert cfg.daemon.realtime.sched_fifo_priority == 0 and not cfg.daemon.realtime.lock_memory
    assert not cfg.daemon.realtime.gc_freeze and tuple(cfg.daemon.realtime.cpu_affinity) == ()
    assert cfg.dbc_path == base.dbc_path and cfg.bus == base.bus
    assert cfg.controller == base.controller and cfg.limits == base.limits
    assert cfg.daemon.stale_timeout_s == base.daemon.stale_timeout_s


# ------------------------------------------------------ a run, bus part stubbed

def _fake_pair(spec: PairSpec, workdir: Path, progress) -> PairResult:
    """What run_pair returns, without processes: summaries shaped like the real ones."""
    cfg = load_daemon_config(spec.config)
    timer = cfg.daemon.trigger == "timer"
    loop = None
    if timer:
        timing = LoopTiming(cfg.controller.period_s)
        for k in range(1000):
            timing.record((20 + k % 7) * 1e-6)
        loop = timing.summary(deadline_misses=0 if cfg.daemon.realtime.sched_fifo_priority else 3)
    daemon = {"latency_us": {"p50": 80.0, "p99": 140.0, "p99.9": 400.0, "max": 600.0, "n": 1000},
              "cpu_pct": 25.0, "overruns": 0, "faults": [], "missed_samples": 0, "loop": loop,
              "realtime": {"sched_fifo": cfg.daemon.realtime.sched_fifo_priority or False},
              "frames": {"sent": {"ValveCommand": 1020}, "received": {}, "rejected": {}},
              "wall_s": 0.4 if spec.lockstep else 1.02, "duration_s": 1.0}
    emulator = {"cpu_pct": 28.0, "realtime": {"sched_fifo": 80},
                "e2e_latency_us": {"p50": 220, "p99": 400, "p99.9": 700, "max": 900.0, "n": 1000}}
    progress(1.0)
    return PairResult(0, 0, daemon, emulator, {"daemon": "", "emulator": ""})


def test_bench_json_shape_with_the_bus_stubbed(monkeypatch, capsys, tmp_path):
    from hil.cli import bench_cmd

    monkeypatch.setattr(bench_bus, "run_pair", _fake_pair)
    monkeypatch.setattr(bench_cmd, "reexec_in_private_netns", lambda: pytest.fail("must not re-execute"))
    monkeypatch.setattr(bench_cmd, "only_loopback", lambda: True)
    monkeypatch.setattr(bench, "controller_step_us", lambda *a, **k: {
        law: {"median": 1.0, "p99": 2.0, "n": 10} for law in ("pid", "rc", "ardsc")})
    real_codec_us = bench_codec.codec_us
    monkeypatch.setattr(bench_codec, "codec_us", lambda *a, **k: real_codec_us(DBC, batches=1))
    monkeypatch.setattr(bench, "plant_real_time_factor", lambda cfg, **k: {
        "simulated_s": 1.0, "wall_s": 0.1, "real_time_factor": 10.0})
    monkeypatch.setattr(bench, "daemon_core_step_us", lambda *a, **k: {
        "encoder_to_command": {"median": 30.0, "p99": 50.0}, "pressures": {"median": 8.0, "p99": 12.0}, "n": 10})
    monkeypatch.setattr(bench, "offline_steps_per_s", lambda *a, **k: {
        "steps": 1000, "wall_s": 0.1, "steps_per_s": 10_000.0})
    out = tmp_path / "bench.json"
    args = build_parser().parse_args(["bench", "--quick", "--json", "--out", str(out), "--keep", str(tmp_path / "k")])
    assert args.run(args) == 1   # the stubbed daemon's 25 % CPU misses its 15 % target
    captured = capsys.readouterr()
    assert "target(s) not met (" in captured.err and "cpu daemon at 1 kHz" in captured.err
    assert "runs faulted: none" in captured.err
    printed = json.loads(captured.out)
    assert printed == json.loads(out.read_text())
    assert set(bench_report.FIGURES) | {"machine", "targets"} <= set(printed)
    assert printed["lockstep_steps_per_s"]["bus"] == pytest.approx(1020 / 0.4)
    assert printed["lockstep_steps_per_s"]["in_process_over_bus"] == pytest.approx(10_000 / (1020 / 0.4))
    assert printed["latency_us"]["p99.9"] == 400.0 and printed["e2e_latency_us"]["p50"] == 220
    assert set(printed["loop"]["realtime"]["jitter_us"]) >= {"p99", "max"}
    assert printed["loop"]["no_realtime"]["deadline_misses"] == 3
    assert printed["cpu_pct"]["daemon"] == 25.0 and printed["cpu_pct"]["emulator"] == 28.0
    assert printed["machine"]["sched_fifo_granted"]["daemon"] == 80
    assert printed["bus_load_pct"]["500000"]["load_pct"] == pytest.approx(86.4)
    assert printed["problems"] == {} and printed["faulted_runs"] == {}
    rows = {r["figure"]: r for r in printed["targets"]}
    assert rows["cpu daemon at 1 kHz"]["met"] is False and rows["daemon latency p99"]["met"] is True
    assert rows["deadline misses, real-time off"]["target"] == "-"
    # the derived configs: the four runs, each a loadable daemon config
    triggers = {d.name: load_daemon_config(d / "daemon.yaml").daemon.trigger for d in (tmp_path / "k").iterdir()}
    assert triggers == {"latency": "sensor", "loop_rt": "timer", "loop_no_rt": "timer", "lockstep": "sensor"}
    table = bench_report.table(printed)
    assert "figure" in table and "met" in table and "controller step ardsc, median" in table
    md = bench_report.markdown(printed)
    assert "| figure | measured | target | met |" in md and md.count("\n|") == len(printed["targets"]) + 2


def _stub_bench(monkeypatch, pair):
    from hil.cli import bench_cmd

    monkeypatch.setattr(bench_bus, "run_pair", pair)
    monkeypatch.setattr(bench_cmd, "only_loopback", lambda: True)
    monkeypatch.setattr(bench, "controller_step_us", lambda *a, **k: {"ardsc": {"median": 1.0, "p99": 2.0, "n": 10}})
    monkeypatch.setattr(bench_codec, "codec_us", lambda *a, **k: {"EncoderPosition": {
        op: {"hil": 1.0, "cantools": 4.0, "ratio": 0.25} for op in ("encode", "decode")}})
    monkeypatch.setattr(bench, "plant_real_time_factor", lambda cfg, **k: {
        "simulated_s": 1.0, "wall_s": 0.1, "real_time_factor": 10.0})
    monkeypatch.setattr(bench, "daemon_core_step_us", lambda *a, **k: {
        "encoder_to_command": {"median": 30.0, "p99": 50.0}, "pressures": {"median": 8.0, "p99": 12.0}, "n": 10})
    monkeypatch.setattr(bench, "offline_steps_per_s", lambda *a, **k: {"steps": 1000, "wall_s": 0.1,
                                                                       "steps_per_s": 10_000.0})


def _lean_pair(fault_in: str | None = None, status: int = 0):
    """_fake_pair with every target met; the run whose derived config sits in ``fault_in`` faults."""
    def pair(spec: PairSpec, workdir: Path, progress) -> PairResult:
        out = _fake_pair(spec, workdir, progress)
        out.daemon["cpu_pct"], out.emulator["cpu_pct"] = 10.0, 10.0
        out.daemon["latency_us"]["p50"], out.emulator["e2e_latency_us"]["p50"] = 50.0, 120.0
        out.daemon["wall_s"] = 0.1 if spec.lockstep else 1.02
        if workdir.name == fault_in:
            out.dae_status = status
            if status == 0:
                out.daemon["faults"] = [{"t_s": 0.5, "code": "scheduling_stall", "reason": "not scheduled 30 ms"}]
        return out
    return pair


def test_bench_exits_0_when_every_target_is_met(monkeypatch, capsys):
    _stub_bench(monkeypatch, _lean_pair())
    args = build_parser().parse_args(["bench", "--quick", "--json"])
    assert args.run(args) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["faulted_runs"] == {} and all(r["met"] is not False for r in printed["targets"])
    assert bench_report.targets_met(printed)


@pytest.mark.parametrize("run, status", [("loop_rt", 0), ("latency", 0), ("lockstep", 1), ("loop_no_rt", 0)])
def test_a_faulted_run_fails_its_targets_and_the_bench(monkeypatch, capsys, run, status):
    _stub_bench(monkeypatch, _lean_pair(run, status))
    args = build_parser().parse_args(["bench", "--quick", "--json"])
    assert args.run(args) == 1
    captured = capsys.readouterr()
    printed = json.loads(captured.out)
    assert list(printed["faulted_runs"]) == [run]
    why = printed["faulted_runs"][run]
    assert (why == ["fault scheduling_stall: not scheduled 30 ms"] if status == 0
            else why == ["exit status daemon 1, emulator 0"])
    assert f"runs faulted: {run}" in captured.err
    behind = [r for r in printed["targets"] if r["run"] == run]
    assert behind and all("faulted" in r["measured"] for r in behind)
    assert all(r["met"] is False for r in behind if r["target"] != "-")
    assert all(r["met"] is not False for r in printed["targets"] if r["run"] != run)
    if run == "loop_rt":
        assert {r["figure"] for r in behind if r["met"] is False} == {"deadline misses, real-time on"}
    if run == "latency":
        assert {"daemon latency p99", "sample -> command p50", "cpu daemon at 1 kHz"} <= {
            r["figure"] for r in behind if r["met"] is False}
    assert f"faulted: run {run}" in bench_report.table(printed)


def test_table_survives_a_failed_bus_run():
    failed = PairResult(1, 0, None, None, {"daemon": "Traceback ...", "emulator": ""})
    bus = {"latency": bench_bus.latency_figures(failed), "loop": {"realtime": bench_bus.loop_figures(failed),
           "no_realtime": None}, "lockstep": bench_bus.lockstep_figures(failed, 0.001),
           "durations_s": {}, "problems": {"latency": bench_bus._problems(failed)}}
    r = bench_report.assemble(machine={"cpu": "x", "cores": 1, "kernel": "k", "python": "3", "date": "d"},
                              quick=True, controller_step_us={}, codec_us={}, bus_load_pct={},
                              plant_free_running={}, offline={}, bus=bus)
    text = bench_report.table(r)
    assert "n/a" in text and "without its summary" in text
    assert all(row["met"] is None for row in r["targets"] if row["figure"].startswith("daemon latency p5"))


def test_bench_refuses_a_rig_bus(capsys):
    from hil.cli import bench_cmd

    assert bench_cmd.emulator_safe_bus({"interface": "udp_multicast", "channel": "239.74.163.2"})
    assert bench_cmd.emulator_safe_bus({"interface": "hil_udp_multicast", "channel": "239.74.163.2"})
    assert bench_cmd.emulator_safe_bus({"interface": "socketcan", "channel": "vcan0"})
    assert not bench_cmd.emulator_safe_bus({"interface": "socketcan", "channel": "can0"})
    assert not bench_cmd.emulator_safe_bus({})
    args = build_parser().parse_args(["bench", "--quick", "--bus", "can0"])
    assert args.run(args) == 2 and "never a rig's bus" in capsys.readouterr().err


# ------------------------------------------- e-stop beside hostile socket clients

def test_operator_socket_bench_accounts_for_every_estop(capsys):
    """`hil bench operator-socket` with small numbers (20 hostile clients, 5 e-stops a phase): the JSON's shape,
    and every e-stop answered or counted as refused; whether the target is met is a figure, not asserted."""
    from hil.daemon.operator_socket import MAX_CLIENTS
    from hil.tools.bench import operator_socket as bench_ctl

    with pytest.raises(SystemExit):
        build_parser("bench").parse_args(["bench", "operator-socket", "--help"])
    assert "hil bench operator-socket --clients 20" in capsys.readouterr().out   # the help has its examples
    args = build_parser("bench").parse_args(["bench", "operator-socket", "--clients", "20", "--estops", "5",
                                             "--interval-s", "0.02", "--settle-s", "0.3", "--no-reconnect", "--json"])
    status = args.run(args)
    result = json.loads(capsys.readouterr().out)
    assert status == (0 if result["target"]["met"] else 1)
    assert result["max_clients"] == MAX_CLIENTS and result["estops_per_phase"] == 5
    assert {k: result["clients"][k] for k in ("total", *bench_ctl.KINDS)} == {"total": 20, "idle": 7, "dribble": 7,
                                                                             "flood": 6}
    for phase in ("quiet", "hostile"):
        e, daemon = result[phase]["estop"], result[phase]["daemon"]
        assert e["sent"] == len(e["outcomes"]) == 5
        assert e["answered"] + e["refused_busy"] + e["refused_other"] == 5 and e["no_answer"] == 0, e
        assert e["answered_ms"]["n"] == e["answered"] and e["all_ms"]["n"] == 5
        assert e["refused_ms"]["n"] == e["refused_busy"] + e["refused_other"]
        assert daemon["served"].get("estop", 0) == e["answered"]   # a refused e-stop never reached the loop
        assert daemon["iterations"] > 0 and 0 <= daemon["slots_in_use"]["max"] <= MAX_CLIENTS
    assert result["quiet"]["estop"]["answered"] == 5                  # nobody else connected
    hostile = result["hostile"]["clients"]["per_kind"]
    assert sum(k["connects"] for k in hostile.values()) >= 20
    e = result["hostile"]["estop"]
    assert result["target"]["met"] == (e["answered"] == 5 and e["answered_ms"]["max"] <= bench_ctl.TARGET_MS)
    assert "verdict: e-stop beside 20 hostile clients" in bench_ctl.table(result)


def test_a_synthesized_trace_replays_bit_exact_as_the_run_recorded_it(tmp_path):
    from hil.tools.bench.replay import measure, synthesize
    from hil.trace.compare import result
    from hil.trace.reader import TraceStream
    from hil.trace.replay import run_core
    from hil.trace.settings import replay_settings
    path = tmp_path / "synthetic.log"
    made = synthesize(path, 1.2)
    assert made["frames"] > 3 * 1200
    out = result(run_core(TraceStream(path), replay_settings(path), keep=False))
    assert out["mismatches"] == 0 and out["commands_compared"] > 1200 and out["view"] == "daemon"
    assert out["recorded_run"] == {"commands_sha256_equal": True, "metrics_equal": True}
    assert out["gaps"]["count"] == 0 and out["faults"] == []
    # the child's figures as the bench prints them: its own wall clock and peak memory, its JSON
    m = measure(["replay", str(path), "--json"])
    assert m["exit_status"] == 0 and m["peak_rss_MB"] > 10 and m["result"]["commands_compared"] == out["commands_compared"]


def test_the_paired_median_and_its_interval_are_the_order_statistics_a_binomial_count_brackets():
    from hil.tools.bench.paired import median_with_ci
    assert median_with_ci([5.0, 1.0, 4.0, 2.0, 3.0]) == (3.0, 1.0, 5.0, 0.9375)  # 5 values: their range, 93.75 %
    median, low, high, coverage = median_with_ci([float(v) for v in range(36)])
    assert (median, low, high) == (17.5, 11.0, 24.0) and 0.95 <= coverage < 0.975  # the 12th and 25th of 36
    assert median_with_ci([2.0] * 10, level=0.5)[1:3] == (2.0, 2.0)
