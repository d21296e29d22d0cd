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
