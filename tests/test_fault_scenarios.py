"""The fault catalogue against the real processes: `hil demo --faults config/faults/X.yaml` per fault.

Lock-step wherever the fault allows (deterministic: the bounds are in simulated
time, from the emulator's first injection to the first zero or disabled
ValveCommand it received); real time for the faults that are about time (the
stale timeout). docs/reliability.md has the table these tests check.
"""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.schema import load_yaml
from tests.procs import ROOT, demo_json, golden_lockstep, longest_stall_ms, require_private_netns

pytestmark = pytest.mark.netns

FAULTS = ROOT / "config" / "faults"
DAEMON = load_daemon_config(DEFAULT_DAEMON_CONFIG)
LIMITS = DAEMON.limits
#: a lost frame in lock-step is published again after this long (wall time) instead of 10 s
RESEND_S = 0.2


@pytest.fixture(autouse=True)
def _netns():
    require_private_netns()


@pytest.fixture(scope="module")
def plant_config(tmp_path_factory) -> Path:
    """The shipped emulator config with a short lock-step resend (frame faults lose frames on purpose)."""
    data = load_yaml(ROOT / "config" / "emulator.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    data["emulator"]["lockstep_resend_s"] = RESEND_S
    path = tmp_path_factory.mktemp("faults") / "emulator.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _run(name: str, tmp_path: Path, plant_config: Path, *, lockstep: bool, duration_s: float = 4.0) -> dict:
    args = ["--faults", str(FAULTS / f"{name}.yaml"), "--duration", str(duration_s), "--keep", str(tmp_path),
            "--plant-config", str(plant_config)] + (["--lockstep"] if lockstep else [])
    run = demo_json(*args, timeout=180)
    logs = {n: (tmp_path / f"{n}.log").read_text() for n in ("daemon", "emulator")}
    assert all("Traceback" not in text for text in logs.values()), logs
    if "exited" not in run["emulator"]:  # (the exit fault leaves no emulator summary)
        assert [i["fault"] for i in run["injected"]] == [load_yaml(FAULTS / f"{name}.yaml")["faults"][0]["fault"]]
    run["logs"] = logs
    return run


def _faulted(run: dict, codes: set[str]) -> dict:
    """One fault of the expected code, in the log and in the status frame; latched after the source recovered."""
    assert len(run["faults"]) == 1 and run["faults"][0]["code"] in codes, run["faults"]
    fault = run["faults"][0]
    assert f"FAULT {fault['code']}" in run["logs"]["daemon"] and fault["reason"] in run["logs"]["daemon"]
    assert run["state_at_stop"] == "fault" and run["final_state"] == "finalized"
    assert run["status_fault"]["code"] == fault["code"], run["status_fault"]
    ended = run["injected"][0]["ended_t_emulator_s"]
    if ended is not None:  # the source recovered well before the end, and the daemon stayed latched
        assert run["emulator"]["sim_time_s"] > ended + 0.1, (ended, run["emulator"]["sim_time_s"])
    assert run["valve_zero_reason"] is None
    return fault


def _rode_through(run: dict) -> None:
    assert run["faults"] == [] and run["state_at_stop"] == "inactive", run["faults"]  # ended at --duration
    assert run["valve_zero_after_fault_ms"] is None and run["valve_zero_reason"].startswith("no fault")
    assert run["exit_status"] == {"daemon": 0, "emulator": 0}


# ----------------------------------------------------------- lock-step

# scenario, fault code (None: ride-through), bound in simulated ms from the injection to the zero command
LOCKSTEP = [
    ("unknown_id_flood", None, None),
    ("pressure_noise", None, None),
    # p1 frozen at a plausible value for 0.5 s: inside every range check; the position loop absorbs the force
    # loop's false error (no pressure plausibility check: docs/reliability.md)
    ("pressure_stuck", None, None),
    # a frame twice in lock-step is the emulator's own way of asking again (plant_emulator.loops): answered
    # twice, never rejected; a lost frame is sent again and the run goes on as without the loss (below)
    ("duplicate", None, None),
    ("drop_one", None, None),
    ("crc", "e2e_errors", 1.0),              # one instant sent again 5 times: the 5th rejection, 0 ms sim
    # the same for a repeated counter; latched, the daemon answers the frames it rejects with zero, echoing the
    # counter they carry, and the emulator takes that echo of what it put on the wire: the run goes on in
    # simulated time (it waited for the 30 s wall-clock stale timeout)
    ("counter_repeat", "e2e_errors", 1.0),
    ("dlc", "e2e_errors", 5.0),              # CylinderPressures: the encoder frames keep the clock going
    ("encoder_jump", "estimator_disagreement", 1.0),
    ("encoder_noise", "estimator_disagreement", 20.0),
    ("encoder_stuck", "tracking_error", 100.0),  # 20 mm at |dx_d/dt| ~ 0.3 m/s: ~ 67 ms
    ("pressure_high", "pressure_limit", 1.0),
    # the law answers the false force; the rate limiter ramps the command, and once the law has pushed it
    # against the limiter 3 steady steps running: command_slew (51 ms sim; bound twice that)
    ("pressure_low", "command_slew", 100.0),
    ("valve_stuck", "valve_feedback", 200.0),
    ("valve_stuck_open", "valve_feedback", 30.0),  # stuck at +2 V: 2 status frames (10 ms each) and one more
    ("sensor_health", "sensor_status", 1.0),       # the first CylinderPressures frame that says OPEN_CIRCUIT
]


@pytest.mark.parametrize("name, code, bound_ms", LOCKSTEP, ids=[c[0] for c in LOCKSTEP])
def test_lockstep_fault(name, code, bound_ms, tmp_path, plant_config):
    run = _run(name, tmp_path, plant_config, lockstep=True)
    if code is None:
        _rode_through(run)
        assert run["frames"]["rejected"] == {} and run["total"]["e_max_mm"] < 1.0  # nothing reached the loop
        return
    fault = _faulted(run, {code})
    assert 0.0 <= run["valve_zero_after_fault_sim_ms"] <= bound_ms, run["valve_zero_after_fault_sim_ms"]
    if name == "sensor_health":  # the reason names frame, signal, raw value and its VAL_ name
        assert fault["reason"] == "CylinderPressures.PressureState = 3 (OPEN_CIRCUIT): healthy when 0 (OK)"


def test_lockstep_lost_frame_costs_wall_time_only(tmp_path, plant_config):
    """drop_one in lock-step: the emulator sends the instant again byte for byte after lockstep_resend_s, the
    daemon gets the frame it missed, and every command is the one of the clean run (the same hash)."""
    clean = demo_json("--lockstep", "--duration", "4.0", "--plant-config", str(plant_config), timeout=180)
    lost = _run("drop_one", tmp_path, plant_config, lockstep=True)
    # one resend at least (more when the daemon was slower than the 0.2 s resend: those are answered with the
    # same frame, taken once), the pressures of it a repeat
    assert lost["emulator"]["resends"] >= 1 and lost["lockstep_repeats"] >= 1, lost["emulator"]
    assert lost["commands_sha256"] == clean["commands_sha256"] and lost["missed_samples"] == 0


def test_lockstep_resends_change_no_command(tmp_path):
    """An emulator that sends each instant again after 20 us without an answer (shorter than any round trip of
    the daemon's, about 100 us here, so nearly every answer crosses a resend, on a fast machine too: at 0.3 ms a
    machine whose daemon answered within 0.2 ms resent only after the run, to nobody): the daemon answers a
    repeat with the same frame, the emulator takes it once, and the
    commands are the golden trace's bit for bit - a stall of a loaded machine longer than lockstep_resend_s
    changed them (CI: the flood demo in the TCG VM)."""
    data = load_yaml(ROOT / "config" / "emulator.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    data["emulator"]["lockstep_resend_s"] = 0.00002
    config = tmp_path / "emulator.yaml"
    config.write_text(yaml.safe_dump(data))
    golden, args = golden_lockstep()
    run = demo_json(*args, "--plant-config", str(config), timeout=180)
    assert run["faults"] == [] and run["frames"]["rejected"] == {} and run["emulator"]["frames"]["rejected"] == {}
    assert run["emulator"]["resends"] > 0 and run["emulator"]["command_retransmissions"] > 0, run["emulator"]
    assert run["commands_sha256"] == golden["result"]["commands_sha256"]


@pytest.mark.parametrize("name", ["supply_drop", "load_step"])
def test_lockstep_plant_change_degrades_without_a_fault(name, tmp_path, plant_config):
    run = _run(name, tmp_path, plant_config, lockstep=True)
    _rode_through(run)
    worst = max(-run["total"]["e_min_mm"], run["total"]["e_max_mm"])
    assert 1.0 < worst < LIMITS.tracking_error_max_m * 1e3 / 2, run["total"]  # felt, and well inside the limit


# ----------------------------------------------------------- real time

SLACK_MS = 10.0  # scheduling slack on a shared machine, beyond the stalls the processes counted
PERIOD_MS = DAEMON.controller.period_s * 1e3
STALE_BOUND_MS = DAEMON.daemon.stale_timeout_s * 1e3 + PERIOD_MS + SLACK_MS  # stale timeout + one period
#: rejected encoder frames: e2e_errors at the 5th (daemon.e2e_fault_count) rejection; a stall of the emulator as
#: long as the stale timeout would race it: both are the safe answer
E2E_OR_STALE = {"e2e_errors", "stale_encoder"}
#: counter_skip: every frame claims 2 periods 1 ms apart: the counter-against-clock check rejects one every
#: stall_detect_s / period frames or so (docs/reliability.md): the 5th within about 3 * 5 periods
E2E_BOUND_MS = DAEMON.daemon.e2e_fault_count * 3 * PERIOD_MS + SLACK_MS


# Real time: the stale timeout is wall time; and in lock-step an instant whose frames were lost is sent again
# until they pass, so simulated time stands still through a drop or a silence (no stale fault to rehearse).
@pytest.mark.parametrize("name, codes, bound_ms", [
    ("drop_burst", {"stale_encoder"}, STALE_BOUND_MS),
    # both watchdogs see their frame vanish; the pressure frame of a period goes out first
    ("silence", {"stale_encoder", "stale_pressure"}, STALE_BOUND_MS),
    ("crc", E2E_OR_STALE, E2E_BOUND_MS),
    ("counter_repeat", E2E_OR_STALE, E2E_BOUND_MS),
    ("counter_skip", E2E_OR_STALE, E2E_BOUND_MS),
    ("duplicate", E2E_OR_STALE, E2E_BOUND_MS),  # each copy a counter_repeat: the 5th 4 periods after the first
], ids=["drop_burst", "silence", "crc", "counter_repeat", "counter_skip", "duplicate"])
def test_realtime_fault_within_its_bound(name, codes, bound_ms, tmp_path, plant_config):
    run = _run(name, tmp_path, plant_config, lockstep=False)
    _faulted(run, codes)
    assert run["valve_zero_after_fault_ms"] <= bound_ms + longest_stall_ms(run), (run["valve_zero_after_fault_ms"],
                                                                                 longest_stall_ms(run))


# Frame losses ride through in real time only: in lock-step a lost frame is published again for the same
# instant with a new alive counter, which the daemon counts as elapsed periods.  The shipped profile accepts
# alive counter steps up to daemon.e2e_max_counter_delta (14): a lost frame is a missed sample, not a reject.
# What the design promises is the ride-through and its counts: the scenario's rejections at most (fewer when
# an emulator stall swallowed the injected frames: it catches up and publishes the current instant), one
# more at most where a stall meets the injection, always below the E2E fault count; the counter rejections
# that the arrival gap explains counted apart (gap_rejections, never an E2E error); samples missed at most
# the scenario's, what the emulator skipped while late, and the frames rejected.
@pytest.mark.parametrize("name, rejects, missed", [
    ("drop_one", 0, 1),      # the next frame steps 2: 1 sample missed
    ("reorder", 1, 1),       # n+1 steps 2; n steps back (15): rejected
    ("delay", 0, 0),         # 2 ms late < the stale timeout
], ids=["drop_one", "reorder", "delay"])
def test_realtime_frame_fault_rides_through_and_is_counted(name, rejects, missed, tmp_path, plant_config):
    run = _run(name, tmp_path, plant_config, lockstep=False)
    _rode_through(run)
    rejected = sum(run["frames"]["rejected"].values())
    unexplained = rejected - run["gap_rejections"]
    assert 0 <= unexplained <= rejects + 1 < DAEMON.daemon.e2e_fault_count, run["frames"]["rejected"]
    skipped = run["emulator"]["late_periods"]
    assert run["missed_samples"] <= missed + skipped + rejected, (run["missed_samples"], skipped)


def test_realtime_emulator_exit_faults_stale_and_the_demo_still_reports(tmp_path, plant_config):
    run = _run("exit", tmp_path, plant_config, lockstep=False)
    # both frames vanish at once; the pressure frame of an instant goes out 10 us before the encoder's, so a
    # watchdog tick can fall between their deadlines (about 1 run in 100): either is the right answer
    codes = [f["code"] for f in run["faults"]]
    assert codes in (["stale_encoder"], ["stale_pressure"]) and run["state_at_stop"] == "fault", run["faults"]
    age_ms = float(run["faults"][0]["reason"].split(" for ")[1].split(" ms")[0])
    assert age_ms <= STALE_BOUND_MS + longest_stall_ms(run), run["faults"][0]["reason"]
    assert run["valve_zero_after_fault_ms"] is None and "SIGKILL" in run["valve_zero_reason"]
    assert run["exit_status"] == {"daemon": 1, "emulator": 0}
