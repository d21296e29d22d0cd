"""Behaviour of scripts/with-vcan itself (runs the real script).

Where the host kernel has no vcan (this project's CI machines) the script runs
the command in a QEMU VM; each VM boot costs ~4-8 s plus 3-10 s per Python
start-up inside, so the checks that need a booted VM share a few boots:

* one probe run (module fixture) checks exit status, separate stdout/stderr,
  vcan0 up with txqueuelen 1000, can-utils, the host python with its
  site-packages opening two python-can SocketCAN buses, and the shared cwd;
* one run checks --timeout (124 + message) and that output streams live;
* one run checks that a boot failure gives 125 with the console log tail.

The rest (usage, missing qemu, not root) fail before any boot and are fast.

Inside the with-vcan VM itself (VCAN_VM_GUEST=1, e.g. when the whole vcan
suite runs under scripts/with-vcan) the host path of the script is exercised
instead and tests that would boot a nested VM are skipped.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.vm

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "with-vcan"

IS_ROOT = os.geteuid() == 0
IN_GUEST = os.environ.get("VCAN_VM_GUEST") == "1"


def _host_has_vcan() -> bool:
    if os.path.exists("/sys/class/net/vcan0") or os.path.isdir("/sys/module/vcan"):
        return True
    if shutil.which("modprobe") is None:
        return False
    return subprocess.run(["modprobe", "-n", "-q", "vcan"], capture_output=True).returncode == 0


HOST_HAS_VCAN = _host_has_vcan()
# Tests may boot the VM where we are root and not already inside the VM.
CAN_BOOT_VM = IS_ROOT and not IN_GUEST
needs_vm_boot = pytest.mark.skipif(not CAN_BOOT_VM, reason="booting the with-vcan VM needs root, outside the VM")
needs_root = pytest.mark.skipif(not IS_ROOT, reason="needs root (the VM path checks root first)")


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    for k in ("WITH_VCAN_FORCE_VM", "WITH_VCAN_QEMU", "VCAN_VM_TIMEOUT", "VCAN_VM_DEBUG", "VCAN_VM_BOOT_TIMEOUT"):
        env.pop(k, None)
    env.update(extra)
    return env


def _functional_env() -> dict[str, str]:
    """Env for the functional checks: the VM path where we can boot it, else the host's vcan."""
    if CAN_BOOT_VM:
        return _env(WITH_VCAN_FORCE_VM="1")
    if HOST_HAS_VCAN:
        return _env()
    pytest.skip("neither a VM (needs root) nor host vcan available")


def run(args, *, env, cwd=None, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(SCRIPT), *args], env=env, cwd=cwd, stdin=subprocess.DEVNULL,
        capture_output=True, text=True, timeout=timeout,
    )


# ------------------------------------------------------------ no VM boot --

def test_help_prints_usage_with_example():
    r = run(["--help"], env=_env(), timeout=30)
    assert r.returncode == 0
    assert "usage: scripts/with-vcan [--timeout S]" in r.stdout
    assert "Example" in r.stdout and "scripts/with-vcan " in r.stdout.split("Example", 1)[1]


def test_usage_errors_exit_125():
    r = run([], env=_env(), timeout=30)
    assert r.returncode == 125
    assert "with-vcan: no command given" in r.stderr
    r = run(["--timeout", "soon", "true"], env=_env(), timeout=30)
    assert r.returncode == 125
    assert "with-vcan:" in r.stderr and "--timeout" in r.stderr


@needs_root
def test_missing_qemu_is_a_clear_125():
    t0 = time.monotonic()
    r = run(["true"], env=_env(WITH_VCAN_FORCE_VM="1", WITH_VCAN_QEMU="/nonexistent"), timeout=120)
    assert r.returncode == 125, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("with-vcan:")]
    assert any("qemu" in ln and "/nonexistent" in ln for ln in lines), r.stderr
    assert time.monotonic() - t0 < 60  # fails before fetching kernels or booting


def test_not_root_is_a_clear_125(tmp_path):
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("setpriv (util-linux) not installed")
    if not IS_ROOT:
        prefix: list[str] = []
    else:
        prefix = [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]
        probe = subprocess.run([*prefix, "test", "-r", str(SCRIPT)], capture_output=True)
        if probe.returncode != 0:
            pytest.skip(f"user nobody cannot read {SCRIPT} here")
    r = subprocess.run(
        [*prefix, "bash", str(SCRIPT), "true"], cwd="/", stdin=subprocess.DEVNULL,
        env=_env(WITH_VCAN_FORCE_VM="1"), capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 125, (r.stdout, r.stderr)
    assert r.stderr.startswith("with-vcan: "), r.stderr
    assert "root" in r.stderr and "VM" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


# ------------------------------------------------- one combined probe run --

PROBE_PY = r"""
import sys, can
print("PY-EXE", sys.executable)
print("PY-CAN-FILE", can.__file__)
with can.Bus(interface="socketcan", channel="vcan0") as rx, \
     can.Bus(interface="socketcan", channel="vcan0") as tx:
    tx.send(can.Message(arbitration_id=0x1A5, data=bytes([1, 2, 3, 4, 5]), is_extended_id=False))
    got = rx.recv(timeout=20)
    print("PY-RECV", None if got is None else f"{got.arbitration_id:x}#{got.data.hex()}")
    print("PY-TX-OWN", tx.recv(timeout=0.2))   # the sender does not get its own frame back
"""

PROBE_SH = r"""
echo OUT-MARK
echo ERR-MARK >&2
ip -details link show vcan0
echo "QLEN=$(cat /sys/class/net/vcan0/tx_queue_len)"
for t in candump cangen canplayer cansend; do
  if command -v "$t" >/dev/null; then echo "TOOL-OK $t"; else echo "TOOL-MISSING $t"; fi
done
candump -n 1 -T 20000 -L vcan0 > candump.log &
sleep 0.5
cansend vcan0 123#DEADBEEF
wait
echo "CANDUMP=$(cat candump.log)"
"$PROBE_PY" probe.py
echo "PY-RC=$?"
echo guest-was-here > from-guest.txt
exit 7
"""


def _host_python() -> str:
    """The python a user of the project gets: `command -v python3` (a pyenv shim here)."""
    return shutil.which("python3") or sys.executable


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    env = _functional_env()
    d = tmp_path_factory.mktemp("with_vcan_probe")
    (d / "probe.py").write_text(PROBE_PY)
    (d / "probe.sh").write_text(PROBE_SH)
    env["PROBE_PY"] = _host_python()
    t0 = time.monotonic()
    r = run(["bash", "probe.sh"], env=env, cwd=d, timeout=600)
    print(f"probe run took {time.monotonic() - t0:.1f}s")
    return r, d


def test_exit_status_passed_through(probe):
    r, _ = probe
    assert r.returncode == 7, (r.stdout, r.stderr)


def test_stdout_and_stderr_are_separate(probe):
    r, _ = probe
    assert "OUT-MARK" in r.stdout and "OUT-MARK" not in r.stderr
    assert "ERR-MARK" in r.stderr and "ERR-MARK" not in r.stdout


def test_vcan0_is_up_with_txqueuelen_1000_and_mtu_72(probe):
    r, _ = probe
    ip = r.stdout.split("OUT-MARK", 1)[1].split("QLEN=", 1)[0]
    head = ip.splitlines()[1]
    assert "vcan0:" in head and "UP" in head.split(">")[0], ip
    assert " mtu 72 " in head, ip  # CANFD_MTU: CAN FD frames pass
    assert "link/can" in ip and "\n    vcan " in ip, ip
    assert "QLEN=1000" in r.stdout


def test_can_utils_usable(probe):
    r, _ = probe
    for t in ("candump", "cangen", "canplayer", "cansend"):
        assert f"TOOL-OK {t}" in r.stdout, r.stdout
    assert "vcan0 123#DEADBEEF" in r.stdout, (r.stdout, r.stderr)


def test_host_python_with_site_packages_sends_and_receives(probe):
    r, _ = probe
    assert "PY-RC=0" in r.stdout, (r.stdout, r.stderr)
    host = subprocess.run(
        [_host_python(), "-c", "import sys, can; print(sys.executable); print(can.__file__)"],
        capture_output=True, text=True, check=True,
    ).stdout.split()
    assert f"PY-EXE {host[0]}" in r.stdout
    assert f"PY-CAN-FILE {host[1]}" in r.stdout
    assert "PY-RECV 1a5#0102030405" in r.stdout
    assert "PY-TX-OWN None" in r.stdout


def test_cwd_is_shared_read_write(probe):
    _, d = probe
    assert (d / "from-guest.txt").read_text() == "guest-was-here\n"
    assert "vcan0 123#DEADBEEF" in (d / "candump.log").read_text()


# --------------------------------------------------------------- timeout --

def test_timeout_kills_and_exits_124_while_output_streams(tmp_path):
    env = _functional_env()
    limit = 25
    t0 = time.monotonic()
    p = subprocess.Popen(
        [str(SCRIPT), "--timeout", str(limit), "sh", "-c", "echo started; exec sleep 600"],
        env=env, cwd=tmp_path, stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        first = p.stdout.readline()
        t_first = time.monotonic()
        out, err = p.communicate(timeout=limit + 60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    t_end = time.monotonic()
    assert p.returncode == 124, err
    assert first == "started\n", (first, out, err)
    assert t_end - t_first > 3, "stdout came only at the end: not streamed"
    assert limit - 1 <= t_end - t0 < limit + 20
    assert f"with-vcan: timed out after {limit}s" in err


# ---------------------------------------------------------- boot failure --

@needs_vm_boot
def test_boot_failure_exits_125_with_console_tail(tmp_path):
    # The boot watchdog fires long before the kernel can reach /init.
    r = run(["true"], env=_env(WITH_VCAN_FORCE_VM="1", VCAN_VM_BOOT_TIMEOUT="1"), cwd=tmp_path, timeout=120)
    assert r.returncode == 125, r.stderr
    assert "with-vcan: VM failed" in r.stderr and "console log tail" in r.stderr
    assert "console.log <==" in r.stderr
    assert "with-vcan: VM did not start the command within 1s" in r.stderr


# ------------------------------------------------------------ host path --

@pytest.mark.vcan  # scripts/test runs it inside the VM, whose kernel has vcan: there it is the host path
@pytest.mark.skipif(not (HOST_HAS_VCAN and IS_ROOT), reason="host kernel has no vcan (scripts/test runs this inside the VM)")
def test_host_path_runs_directly(tmp_path):
    r = run(["sh", "-c", "echo VCAN_VM_GUEST=${VCAN_VM_GUEST:-}; cat /sys/class/net/vcan0/tx_queue_len; "
             "cat /sys/class/net/vcan0/flags; exit 3"], env=_env(), cwd=tmp_path, timeout=60)
    assert r.returncode == 3, r.stderr
    lines = r.stdout.split()
    assert lines[0] == f"VCAN_VM_GUEST={'1' if IN_GUEST else ''}"
    assert lines[1] == "1000"
    assert int(lines[2], 16) & 1  # IFF_UP
