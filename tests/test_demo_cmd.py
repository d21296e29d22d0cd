"""`hil demo`'s table lines and the timing-fault hint, on hand-made summaries (no processes)."""
from __future__ import annotations

from pathlib import Path

from hil.cli.demo_cmd import demo_table, timing_fault_hint


def _summary(**extra) -> dict:
    s = {"latency_us": {"p50": 70.0, "p99": 90.0, "max": 300.0}, "e2e_latency_us": {"p50": 170.0, "p99": 220.0},
         "frames": {"rejected": {}}, "faults": [], "lockstep": False, "final_state": "finalized", "overruns": 0,
         "frames_lost": {"ValveCommand": 0}, "cpu_pct": 20.0, "rss_kB": {"start": 1, "end": 1},
         "emulator": {"frames": {"rejected": {}}, "cpu_pct": 15.0, "late_periods": 3, "max_lateness_us": 812.4}}
    s.update(extra)
    return s


def test_table_shows_stalls_and_emulator_lateness():
    text = demo_table(_summary(stalls={"count": 2, "longest_ms": 7.25}))
    assert "stalls of the daemon 2 (longest 7.2 ms)" in text
    assert "emulator late periods 3" in text and "max lateness 812 us" in text


def test_table_shows_a_dash_without_stalls():
    assert "stalls of the daemon -" in demo_table(_summary())
    assert "stalls of the daemon 0 (longest -)" in demo_table(_summary(stalls={"count": 0, "longest_ms": None}))
    emu = {"frames": {"rejected": {}}}
    assert "emulator late periods -  max lateness -" in demo_table(_summary(emulator=emu))


def test_hint_only_for_timing_faults():
    cfg = Path("config/daemon.yaml")
    for code in ("stale_encoder", "stale_pressure", "scheduling_stall"):
        hint = timing_fault_hint(_summary(faults=[{"code": code, "t_s": 1.0, "reason": "r"}]), cfg)
        assert hint and "hil doctor --config config/daemon.yaml" in hint and code in hint
    assert timing_fault_hint(_summary(faults=[{"code": "encoder_jump", "t_s": 1.0, "reason": "r"}]), cfg) is None
    assert timing_fault_hint(_summary(), cfg) is None


def test_a_daemon_stopped_at_the_wall_limit_is_reported_as_cut(tmp_path):
    """A lock-step run too slow for its wall-clock limit: SIGTERM stops the daemon cleanly (exit 0, no fault), so
    the summary looked like a whole run of fewer commands (the VM's flood demo: a commands_sha256 that differed
    for no visible reason).  Now the pair says it was cut."""
    import pytest

    from hil.tools.experiment import PairSpec, run_pair
    from tests.procs import ROOT, require_private_netns
    require_private_netns()
    spec = PairSpec(config=ROOT / "config" / "daemon.yaml", plant_config=ROOT / "config" / "emulator.yaml",
                    duration_s=60.0, controller="pid", case=1, gains=None, lockstep=True, wall_limit_s=4.0)
    pair = run_pair(spec, tmp_path, lambda _f: None)
    assert pair.cut_at_s == pytest.approx(4.0) and pair.dae_status == 0
    assert pair.daemon is not None and pair.daemon["duration_s"] < 60.0


def test_only_an_ip_multicast_bus_reexecutes_in_a_private_netns(monkeypatch):
    """The network rule of a pair (hil demo, hil test --lockstep): the --bus profile wins over the config's."""
    import hil.tools.experiment as experiment
    calls = []
    monkeypatch.setattr(experiment, "reexec_in_private_netns", lambda: calls.append("reexec"))
    experiment.enter_private_netns(None, {"interface": "hil_udp_multicast", "channel": "239.0.0.1"})
    assert calls == ["reexec"]
    experiment.enter_private_netns("vcan", {"interface": "hil_udp_multicast", "channel": "239.0.0.1"})
    experiment.enter_private_netns(None, {"interface": "socketcan", "channel": "vcan0"})
    assert calls == ["reexec"]
    experiment.enter_private_netns("udp_multicast_stock", {"interface": "socketcan", "channel": "vcan0"})
    assert calls == ["reexec", "reexec"]


def test_a_pair_without_its_summaries_prints_both_logs_and_why(tmp_path, monkeypatch, capsys):
    """No processes: run_pair stands in for a daemon that died with a traceback."""
    import hil.cli.demo_cmd as demo_cmd
    from hil.cli.main import main
    from hil.tools.experiment import PairResult
    isolated = []
    monkeypatch.setattr(demo_cmd, "enter_private_netns", lambda bus, configured: isolated.append(bus))
    monkeypatch.setattr(demo_cmd, "run_pair", lambda spec, workdir, progress: PairResult(
        1, 0, None, {"frames": {}}, {"emulator": "emulator started\n", "daemon": "Traceback (most recent call last)\n"}))
    assert main(["demo", "--keep", str(tmp_path), "--duration", "1", "--bus", "vcan"]) == 1
    assert isolated == ["vcan"]
    err = capsys.readouterr().err
    assert err == ("--- emulator log ---\nemulator started\n--- daemon log ---\nTraceback (most recent call last)\n"
                   "hil demo: a process ended without its summary (daemon exit 1, emulator exit 0); logs above\n")
