"""The 60 s soak of CI: a real-time `hil demo` whose daemon must lose nothing and not grow.

`hil demo --duration 600` is the benchmark version (docs/reliability.md); this
one runs in CI. The RSS bound: the daemon keeps no per-step record (streaming
tracking metrics, preallocated histograms), so its RSS should not move at all
over the loop; 60 s at 1 kHz is 60 000 steps, and 512 kB allows less than 9
bytes per step: any per-step record (a float in a list is 32 bytes) fails it.
"""
from __future__ import annotations

import pytest

from tests.procs import assert_rejections_explained, demo_json, require_private_netns

pytestmark = pytest.mark.netns

DURATION_S = 60.0
RSS_GROWTH_MAX_KB = 512


def test_sixty_second_real_time_soak_loses_nothing_and_does_not_grow():
    require_private_netns()
    run = demo_json("--duration", str(DURATION_S), timeout=300)
    assert run["faults"] == [] and run["state_at_stop"] == "inactive", run["faults"]  # closed loop throughout
    # the run ends on the first sample at or past DURATION_S; samples the emulator skipped count as periods, so that
    # last step may land up to missed_samples periods (1 ms, config/daemon.yaml) past it (CI once: 60.002 s)
    assert DURATION_S - 1e-9 <= run["duration_s"] <= DURATION_S + run["missed_samples"] * 1e-3 + 1e-9, \
        (run["duration_s"], run["missed_samples"])
    # nothing lost between the processes; samples missed only where the emulator was late and skipped them
    # (it catches up), and counter rejections only where that gap or a stall of the emulator explains them
    # (docs/reliability.md)
    lost = run["frames_lost"]
    assert (lost["ValveCommand"], lost["ControllerStatus"]) == (0, 0), lost
    assert lost["EncoderPosition"] <= run["emulator"]["late_periods"], (lost, run["emulator"]["late_periods"])
    assert_rejections_explained(run)
    assert run["emulator"]["frames"]["rejected"] == {}
    # every period stepped: a command sent, or superseded in a stall, or a sample the emulator skipped
    assert run["latency_us"]["n"] + run["superseded_commands"] + run["missed_samples"] >= DURATION_S * 1000
    rss = run["rss_kB"]
    assert 0 < rss["start"] and rss["growth"] <= RSS_GROWTH_MAX_KB, rss
