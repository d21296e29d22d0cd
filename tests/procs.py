"""Helpers to run the real processes (hil, plant-emulator) from tests."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hil.transport.bus import only_loopback

ROOT = Path(__file__).resolve().parent.parent


#: the golden lock-step trace's sidecar (ARDSC, case 2, 2.5 s, recorded over udp_multicast on the host): its
#: ``result.commands_sha256`` is what the same experiment must command over any transport (tests/data/README.md)
GOLDEN_LOCKSTEP = ROOT / "tests" / "data" / "lockstep_ardsc_case2.log.meta.json"


def golden_lockstep() -> tuple[dict, list[str]]:
    """The golden trace's sidecar, and the `hil demo` arguments that repeat its experiment."""
    meta = json.loads(GOLDEN_LOCKSTEP.read_text())
    return meta, ["--lockstep", "--controller", meta["controller"], "--case", "2", "--duration", str(meta["duration_s"])]


def longest_stall_ms(run: dict) -> float:
    """The longest time either process of a `hil demo --json` run was not scheduled, as each counted it: what
    a wall-clock bound must allow for on a machine that is not real-time (the design rides through it, and
    says so)."""
    daemon = run["stalls"]["longest_ms"] or 0.0
    emulator = (run["emulator"].get("stalls") or {}).get("longest_ms") or 0.0
    return max(daemon, emulator)


def assert_rejections_explained(run: dict) -> None:
    """A real-time run's counter rejections: those the arrival gap explains are counted apart (gap_rejections,
    docs/reliability.md); beyond them at most one per stall of the emulator (a frame it sent late, then one on
    time: the counter stepped further than the arrival gap shows), and none without a stall."""
    rejected = sum(run["frames"]["rejected"].values())
    unexplained = rejected - run["gap_rejections"]
    stalls = run["emulator"]["stalls"]["count"]
    assert 0 <= unexplained <= stalls, (run["frames"]["rejected"], run["gap_rejections"], run["emulator"]["stalls"])


def require_private_netns() -> None:
    """IP multicast (udp_multicast profiles) tests must run inside a private network namespace (network rule):
    fail loudly otherwise."""
    if not only_loopback():
        pytest.fail("this test sends udp_multicast and must run inside a private network namespace with "
                    "loopback alone: run it through scripts/test (or unshare -n, see README)", pytrace=False)


def hil(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def demo_json(*args: str, timeout: float = 300.0) -> dict:
    """Run `hil demo --json ARGS`; the JSON object it printed (the test fails with its stderr otherwise)."""
    proc = hil("demo", "--json", *args, timeout=timeout)
    assert proc.returncode == 0, f"hil demo {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stdout
    return strict_json(lines[0])


def strict_json(text: str) -> dict:
    """``json.loads`` that refuses NaN and Infinity, as every strict parser (jq, a browser) does."""
    def refuse(constant: str) -> None:
        raise AssertionError(f"not JSON: {constant} in {text[:200]}...")
    return json.loads(text, parse_constant=refuse)


def start(module: str, *args: str, stderr=subprocess.PIPE) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=stderr,
                            text=True, cwd=ROOT)
