"""The deploy kit (deploy/): systemd units, the CAN interface files, and the commands of deploy/README.md.

Checks that fail when a file drifts from what the daemon needs: the unit's keys
(SCHED_FIFO, memory lock, SIGTERM, no restart into an active valve), its
ExecStart parsed by ``hil``'s own argument parser, its ExecStartPre can0 check
run against canned ``ip -details`` output, the bit rate and bus-off restart in
both CAN variants, and the README's config edit, polarity-check frames and
``hil`` command lines executed or parsed here.  ``systemd-analyze verify`` runs
where it is installed.
"""
from __future__ import annotations

import configparser
import os
import re
import shlex
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from hil.transport.bus import profile_names, resolve_profile
from hil.cli.main import build_parser
from hil.codec import Codec
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
UNIT = DEPLOY / "vccs-hil.service"
NETWORK = DEPLOY / "can0.network"
ONESHOT = DEPLOY / "can0-setup.service"
README = DEPLOY / "README.md"
DBC = ROOT / "dbc" / "vccs.dbc"

CAN_DEVICE_UNIT = "sys-subsystem-net-devices-can0.device"
BITRATE = 1_000_000
RESTART_S = 0.1


# ------------------------------------------------------------------ parsing

def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A systemd-style INI file: section -> key -> every value in order (systemd keeps repeats).

    systemd.syntax(7): '#' and ';' start comment lines; a line ending in a backslash
    continues on the next, the backslash replaced by a space.
    """
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in path.read_text().splitlines():
        line = pending + raw if pending else raw.strip()
        if not pending and (not line or line[0] in "#;"):
            continue
        if line.endswith("\\"):
            pending = line[:-1] + " "
            continue
        pending = ""
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path.name}: {line!r} before any [section]"
        assert "=" in line, f"{path.name}: not a key=value line: {line!r}"
        key, value = line.split("=", 1)
        current.setdefault(key.strip(), []).append(value.strip())
    assert not pending, f"{path.name}: ends inside a continued line"
    return sections


def last(unit: dict, section: str, key: str) -> str | None:
    """The effective value of a single-valued key: the last assignment wins."""
    values = unit.get(section, {}).get(key)
    return values[-1] if values else None


def words(unit: dict, section: str, key: str) -> list[str]:
    """A list-valued key (After=, Requires=, ...): every assignment, space-separated, accumulated."""
    return [w for v in unit.get(section, {}).get(key, []) for w in v.split()]


def commented_values(path: Path, key: str) -> list[str]:
    """Values of ``#Key=...`` lines: the optional settings shipped commented out."""
    return [line[len(key) + 2:].strip() for line in path.read_text().splitlines() if line.startswith(f"#{key}=")]


def hil_args(command_line: str) -> list[str]:
    """The arguments after the program name of a `/usr/local/bin/hil ...` command line."""
    argv = shlex.split(command_line)
    assert argv and argv[0] == "/usr/local/bin/hil", f"not the hil of the documented install: {argv[:1]}"
    return argv[1:]


def parse_hil(args: list[str]):
    """hil's argument parser on args; an unknown option or bad value fails the test with argparse's message."""
    try:
        return build_parser().parse_args(args)
    except SystemExit as exc:  # argparse prints the reason on stderr
        pytest.fail(f"`hil {' '.join(args)}` is refused by hil's argument parser (exit {exc.code})")


def si_number(value: str) -> float:
    """systemd's K/M/G prefixes with base 1000 (BitRate=)."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)([KMG]?)", value)
    assert m, f"not a number with an optional K/M/G prefix: {value!r}"
    return float(m.group(1)) * {"": 1, "K": 1e3, "M": 1e6, "G": 1e9}[m.group(2)]


def timespan_s(value: str) -> float:
    """A systemd time span (RestartSec=): '100ms', '0.1s', '0.1', 'infinity'."""
    if value == "infinity":
        return float("inf")
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "": 1.0, "min": 60.0}
    total, pos = 0.0, 0
    for m in re.finditer(r"\s*(\d+(?:\.\d+)?)\s*([a-z]*)", value):
        assert m.start() == pos and m.group(2) in units, f"not a time span: {value!r}"
        total += float(m.group(1)) * units[m.group(2)]
        pos = m.end()
    assert pos == len(value) and pos, f"not a time span: {value!r}"
    return total


@pytest.fixture(scope="module")
def unit() -> dict:
    return parse_unit(UNIT)


@pytest.fixture(scope="module")
def network() -> dict:
    return parse_unit(NETWORK)


@pytest.fixture(scope="module")
def oneshot() -> dict:
    return parse_unit(ONESHOT)


@pytest.fixture(scope="module")
def readme() -> str:
    return README.read_text()


# ------------------------------------------------------------- the INI files

@pytest.mark.parametrize("path", [UNIT, NETWORK, ONESHOT], ids=lambda p: p.name)
def test_files_parse_as_ini(path: Path) -> None:
    cp = configparser.ConfigParser(strict=False, interpolation=None, comment_prefixes=("#", ";"))
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read_string(path.read_text(), source=str(path))
    expected = {"vccs-hil.service": {"Unit", "Service", "Install"},
                "can0-setup.service": {"Unit", "Service", "Install"},
                "can0.network": {"Match", "CAN"}}[path.name]
    assert expected <= set(cp.sections()), f"{path.name}: sections {cp.sections()}"
    assert parse_unit(path)  # and the systemd reading (continuations, repeated keys) agrees it is well formed


def _verify_copy(src: Path, dst_dir: Path, stand_ins: dict[str, Path]) -> Path:
    """The unit with executables that exist only on a rig replaced by a stand-in, for systemd-analyze."""
    text = src.read_text()
    for missing, stand_in in stand_ins.items():
        text = text.replace(missing, str(stand_in))
    out = dst_dir / src.name
    out.write_text(text)
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_accepts_both_units(tmp_path: Path) -> None:
    stand_in = tmp_path / "stand-in"
    stand_in.write_text("#!/bin/sh\nexit 0\n")
    stand_in.chmod(stand_in.stat().st_mode | stat.S_IXUSR)
    stand_ins = {"/usr/local/bin/hil": stand_in}  # installed on the rig (deploy/README.md, Install)
    if not Path("/sbin/ip").exists():
        stand_ins["/sbin/ip"] = stand_in
    units = [_verify_copy(p, tmp_path, stand_ins) for p in (UNIT, ONESHOT)]
    proc = subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, units)],
                          capture_output=True, text=True, timeout=60)
    ours = [line for line in (proc.stdout + proc.stderr).splitlines()
            if any(u.name in line for u in units)]
    assert not ours, f"systemd-analyze verify (exit {proc.returncode}):\n" + "\n".join(ours)
    if proc.returncode != 0:  # nothing about our units: this machine's systemd cannot verify offline
        pytest.skip(f"systemd-analyze verify failed on this machine: {(proc.stdout + proc.stderr).strip()[:300]}")


# ------------------------------------------------------------ vccs-hil.service

def test_unit_real_time_keys_match_the_daemon_config(unit: dict) -> None:
    svc = "Service"
    assert last(unit, svc, "CPUSchedulingPolicy") == "fifo"
    priority = int(last(unit, svc, "CPUSchedulingPriority"))
    cfg = load_daemon_config(DEFAULT_DAEMON_CONFIG).daemon.realtime
    assert priority == cfg.sched_fifo_priority, \
        "the unit and daemon.realtime.sched_fifo_priority should ask for the same SCHED_FIFO priority"
    rtprio = last(unit, svc, "LimitRTPRIO")
    assert rtprio is not None and int(rtprio) >= priority, \
        "LimitRTPRIO below the daemon's own sched_setscheduler request (hil/realtime.py) would be refused"
    assert last(unit, svc, "LimitMEMLOCK") == "infinity", "mlockall(MCL_CURRENT | MCL_FUTURE) needs an unlimited RLIMIT_MEMLOCK"
    assert last(unit, svc, "RestrictRealtime") in (None, "no"), "RestrictRealtime=yes refuses SCHED_FIFO"
    assert last(unit, svc, "PrivateNetwork") in (None, "no"), "PrivateNetwork=yes hides can0"
    assert commented_values(UNIT, "CPUAffinity"), "the optional CPUAffinity= line (commented) is missing"
    families = words(unit, svc, "RestrictAddressFamilies")
    assert not families or "AF_CAN" in families, "RestrictAddressFamilies= without AF_CAN: no SocketCAN socket"


def test_unit_waits_for_can0(unit: dict) -> None:
    assert CAN_DEVICE_UNIT in words(unit, "Unit", "Requires") + words(unit, "Unit", "BindsTo")
    assert CAN_DEVICE_UNIT in words(unit, "Unit", "After"), "Requires= without After= starts both at once"
    assert "can0-setup.service" in words(unit, "Unit", "After")


def test_unit_stops_with_sigterm(unit: dict) -> None:
    assert last(unit, "Service", "KillSignal") in ("SIGTERM", "TERM", "15"), \
        "the daemon zeroes and disables the valve on SIGTERM (and SIGINT), not on other signals"
    stop = last(unit, "Service", "TimeoutStopSec")
    assert stop is not None and 0 < timespan_s(stop) < float("inf")


# systemd.service(5), table 2: which exit causes each Restart= value restarts on.
CLEAN_SIGNALS = {"SIGHUP", "SIGINT", "SIGTERM", "SIGPIPE"}
RESTARTS_ON = {
    "no": set(),
    "always": {"clean", "unclean-exit", "unclean-signal", "timeout", "watchdog"},
    "on-success": {"clean"},
    "on-failure": {"unclean-exit", "unclean-signal", "timeout", "watchdog"},
    "on-abnormal": {"unclean-signal", "timeout", "watchdog"},
    "on-watchdog": {"watchdog"},
    "on-abort": {"unclean-signal"},
}


def would_restart(restart: str, prevent: list[str], success: list[str], *, status: int | None = None,
                  signal: str | None = None) -> bool:
    """systemd's restart decision for a main process that exited with ``status`` or died of ``signal``."""
    if status is not None and str(status) in prevent or signal is not None and signal in prevent:
        return False
    if status is not None:
        kind = "clean" if status == 0 or str(status) in success else "unclean-exit"
    else:
        kind = "clean" if signal in CLEAN_SIGNALS or signal in success else "unclean-signal"
    return kind in RESTARTS_ON[restart]


def test_would_restart_model() -> None:
    assert would_restart("on-failure", [], [], status=1)
    assert not would_restart("on-failure", ["1"], [], status=1)
    assert would_restart("on-abnormal", [], [], signal="SIGKILL")
    assert not would_restart("on-abnormal", [], [], status=1)
    assert would_restart("always", [], [], status=0)
    assert not would_restart("no", [], [], signal="SIGSEGV")


def test_unit_never_restarts_into_an_active_valve(unit: dict) -> None:
    """Exit 1 is a latched fault (runner.run); a crash leaves the rig's state unknown: neither restarts."""
    restart = last(unit, "Service", "Restart") or "no"
    assert restart in RESTARTS_ON, f"unknown Restart={restart}"
    prevent = words(unit, "Service", "RestartPreventExitStatus")
    success = words(unit, "Service", "SuccessExitStatus")
    assert "1" not in success, "SuccessExitStatus=1 would hide a latched fault: the unit must end 'failed'"
    outcomes = {"exit 0 (clean stop, --duration reached)": {"status": 0},
                "exit 1 (latched fault, or an unhandled exception)": {"status": 1},
                "exit 2 (config refused)": {"status": 2}, "exit 3 (bus not opened)": {"status": 3},
                "SIGKILL (OOM killer, TimeoutStopSec)": {"signal": "SIGKILL"},
                "SIGSEGV": {"signal": "SIGSEGV"}, "SIGABRT": {"signal": "SIGABRT"}}
    restarting = [name for name, how in outcomes.items() if would_restart(restart, prevent, success, **how)]
    assert not restarting, f"Restart={restart} restarts the daemon (which then goes active by itself) after: " + \
        ", ".join(restarting)


def test_unit_sandbox(unit: dict) -> None:
    svc = "Service"
    assert last(unit, svc, "User") == "vccs-hil"
    assert last(unit, svc, "NoNewPrivileges") == "yes"
    assert last(unit, svc, "ProtectSystem") == "strict"
    writable = words(unit, svc, "ReadWritePaths")
    assert "/var/log/vccs-hil" in [w.lstrip("-") for w in writable]
    assert last(unit, svc, "WorkingDirectory") == "/var/log/vccs-hil"


def test_execstart_parses_with_hils_own_parser(unit: dict) -> None:
    starts = unit["Service"].get("ExecStart", [])
    assert len(starts) == 1, f"one ExecStart= for a Type={last(unit, 'Service', 'Type')} service, got {starts}"
    line = starts[0]
    assert line[:1] not in "-@:+!|", "no ExecStart prefix: a failing daemon must fail the unit, with its privileges dropped"
    args = parse_hil(hil_args(line))
    assert args.command == "run"
    assert args.config == Path("/etc/vccs-hil/daemon.yaml")
    assert args.bus in profile_names(), f"--bus {args.bus}: not a shipped bus profile"
    assert resolve_profile(args.bus, "--bus") == {"interface": "socketcan", "channel": "can0"}
    assert not args.lockstep, "a rig cannot run in lock-step with an emulator"
    assert args.duration is None, "the service runs until it is stopped"
    assert args.record is None or args.record.is_absolute()


def test_commented_execstart_alternatives_parse_too() -> None:
    alternatives = commented_values(UNIT, "ExecStart")
    assert alternatives, "the recording ExecStart= variant (commented) is missing"
    for line in alternatives:
        args = parse_hil(hil_args(line))
        assert args.command == "run" and args.record is not None and args.record.is_absolute()
        assert str(args.record).startswith("/var/log/vccs-hil/"), "ProtectSystem=strict: only ReadWritePaths are writable"


def test_the_parser_check_catches_a_typo() -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--confg", "/etc/vccs-hil/daemon.yaml"])


# ------------------------------------------------ ExecStartPre: the can0 check

def execstartpre_script(unit: dict) -> str:
    pre = unit["Service"].get("ExecStartPre", [])
    assert len(pre) == 1
    raw = pre[0]
    assert "$" not in raw.replace("$$", ""), "a single $ would be expanded by systemd: write $$ for the shell"
    assert "%" not in raw.replace("%%", ""), "a single % is a systemd specifier: write %% for the shell"
    argv = shlex.split(raw.replace("$$", "$"))
    assert argv[:2] == ["/bin/sh", "-c"] and len(argv) == 3, argv
    return argv[2]


IP_UP = """\
5: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode DEFAULT group default qlen 1000
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can state ERROR-ACTIVE (berr-counter tx 0 rx 0) restart-ms 100
\t  bitrate 1000000 sample-point 0.750
\t  tq 50 prop-seg 7 phase-seg1 7 phase-seg2 5 sjw 1
\t  mcp251x: tseg1 3..16 tseg2 2..8 sjw 1..4 brp 1..64 brp-inc 1
\t  clock 8000000 numtxqueues 1 numrxqueues 1 gso_max_size 65536 gso_max_segs 65535
"""
IP_FIXED_BITRATES = """\
5: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode DEFAULT group default qlen 1000
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can state ERROR-ACTIVE (berr-counter tx 0 rx 0) restart-ms 100
\t  bitrate 1000000
\t     [   20000,    50000,   125000,   250000,   500000,  1000000 ]
"""
IP_CASES = {
    "up at 1 Mbit/s": (IP_UP, 0, None),
    "up at 1 Mbit/s, fixed-bitrate driver": (IP_FIXED_BITRATES, 0, None),
    "listen-only": (IP_UP.replace("can state", "can <LISTEN-ONLY> state"), 1, "listen-only"),
    "listen-only among other modes": (IP_UP.replace("can state", "can <LOOPBACK,LISTEN-ONLY> state"), 1, "listen-only"),
    "500 kbit/s": (IP_UP.replace("bitrate 1000000", "bitrate 500000"), 1, "not at bitrate"),
    "10 Mbit/s": (IP_UP.replace("bitrate 1000000", "bitrate 10000000"), 1, "not at bitrate"),
    "1 Mbit/s only in the CAN FD data phase": (
        IP_UP.replace("bitrate 1000000", "bitrate 500000") + "\t  dbitrate 1000000 dsample-point 0.750\n", 1, "not at bitrate"),
    "down": (IP_UP.replace("<NOARP,UP,LOWER_UP,ECHO>", "<NOARP,ECHO>").replace("state UP", "state DOWN"), 1, "not up after"),
    "no such device": ('Device "can0" does not exist.\n', 1, "not up after"),
}


@pytest.mark.skipif(not Path("/bin/sh").exists(), reason="no /bin/sh")
@pytest.mark.parametrize("case", list(IP_CASES))
def test_execstartpre_refuses_a_can0_the_daemon_cannot_use(case: str, unit: dict, tmp_path: Path) -> None:
    output, expected_status, message = IP_CASES[case]
    script = execstartpre_script(unit)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (tmp_path / "ip.out").write_text(output)
    calls = tmp_path / "ip.calls"
    # `ip -details link show dev can0` prints the canned text; `sleep` returns at once.
    (bin_dir / "ip").write_text(f'#!/bin/sh\necho "$*" >> {calls}\ncat {tmp_path / "ip.out"}\n')
    (bin_dir / "sleep").write_text("#!/bin/sh\nexit 0\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '/usr/bin:/bin')}"}
    proc = subprocess.run(["/bin/sh", "-c", script], capture_output=True, text=True, env=env, timeout=30)
    assert proc.returncode == expected_status, f"{case}: exit {proc.returncode}, stderr {proc.stderr!r}"
    if message:
        assert message in proc.stderr, proc.stderr
    invocations = calls.read_text().splitlines()
    assert invocations and all(a.split() == ["-details", "link", "show", "dev", "can0"] for a in invocations)
    if message == "not up after":
        assert len(invocations) == 10, "waits 10 x 1 s for networkd or the oneshot to bring can0 up"


# ----------------------------------------------------------- the CAN interface

def test_network_file(network: dict) -> None:
    assert last(network, "Match", "Name") == "can0"
    assert si_number(last(network, "CAN", "BitRate")) == BITRATE
    restart = last(network, "CAN", "RestartSec")
    assert restart is not None, "no RestartSec=: networkd leaves bus-off recovery off"
    assert timespan_s(restart) == pytest.approx(RESTART_S), "RestartSec= 0 or infinity turns the restart off"
    assert last(network, "CAN", "ListenOnly") in (None, "no", "false", "0")
    assert "TransmitQueueLength" not in network.get("Link", {}), \
        "TransmitQueueLength= belongs in a .link file (systemd.link); in a .network it is ignored"
    assert last(network, "Link", "RequiredForOnline") == "no"


def test_oneshot_configures_can0_like_the_network_file(oneshot: dict) -> None:
    svc = oneshot["Service"]
    assert last(oneshot, "Service", "Type") == "oneshot" and last(oneshot, "Service", "RemainAfterExit") == "yes"
    assert CAN_DEVICE_UNIT in words(oneshot, "Unit", "BindsTo") and CAN_DEVICE_UNIT in words(oneshot, "Unit", "After")
    assert "vccs-hil.service" in words(oneshot, "Unit", "Before")
    commands = [shlex.split(c) for c in svc["ExecStart"]]
    for argv in commands:
        assert Path(argv[0]).name == "ip" and argv[1:4] == ["link", "set", "can0"], argv
    ops = [argv[4:] for argv in commands]
    i_down, i_type, i_up = ops.index(["down"]), next(i for i, o in enumerate(ops) if o[:2] == ["type", "can"]), ops.index(["up"])
    assert i_down < i_type < i_up, "`ip link set can0 type can ...` needs the interface down, and up comes last"
    params = ops[i_type][2:]
    opts = dict(zip(params[::2], params[1::2]))
    assert len(params) % 2 == 0 and int(opts["bitrate"]) == BITRATE
    assert int(opts["restart-ms"]) == round(RESTART_S * 1000)
    assert opts.get("listen-only") == "off", "clear a wiring check's listen-only mode"
    assert ["txqueuelen", "1000"] in ops
    assert [shlex.split(c)[4:] for c in svc.get("ExecStop", [])] == [["down"]]


@pytest.mark.skipif(shutil.which("ip") is None, reason="no iproute2")
def test_oneshot_ip_options_exist() -> None:
    """Every option of the `type can` line is one iproute2 knows (its usage text)."""
    usage = subprocess.run(["ip", "link", "set", "dev", "lo", "type", "can", "help"],
                           capture_output=True, text=True, timeout=10)
    text = usage.stdout + usage.stderr
    if "Usage" not in text:
        pytest.skip("this iproute2 prints no CAN usage")
    line = next(c for c in parse_unit(ONESHOT)["Service"]["ExecStart"] if " type can " in c)
    params = shlex.split(line)[6:]
    for option in params[::2]:
        assert f"[ {option} " in text, f"`{option}` is not an option of `ip link set DEVICE type can`"


# ------------------------------------------------------------------ README

def readme_code_blocks(text: str) -> list[str]:
    return re.findall(r"```sh\n(.*?)```", text, flags=re.S)


def readme_hil_commands(text: str) -> list[list[str]]:
    """Each `hil ...` command in the README's sh blocks, cut at a shell operator or comment."""
    commands = []
    for block in readme_code_blocks(text):
        for line in block.splitlines():
            if not line.startswith("hil "):
                continue
            lex = shlex.shlex(line, posix=True, punctuation_chars=True)
            lex.whitespace_split = True
            argv = []
            for token in lex:
                if token in ("|", ">", ">>", "&&", ";", "||", "&"):
                    break
                argv.append(token)
            commands.append(argv[1:])
    return commands


def test_readme_hil_commands_parse(readme: str, capsys: pytest.CaptureFixture[str]) -> None:
    commands = readme_hil_commands(readme)
    seen = {args[0] for args in commands}
    assert {"run", "report", "replay"} <= seen, f"the README's steps use hil run, report and replay; found {seen}"
    for args in commands:
        if "--help" in args or "-h" in args:  # argparse prints the help and exits 0
            with pytest.raises(SystemExit) as exc:
                build_parser().parse_args(args)
            assert exc.value.code == 0, f"`hil {' '.join(args)}`: {capsys.readouterr().err}"
        else:
            parse_hil(args)


def test_readme_first_run_is_the_briefs(readme: str) -> None:
    runs = [parse_hil(a) for a in readme_hil_commands(readme) if a[0] == "run" and "--help" not in a]
    first = [r for r in runs if r.record is not None]
    assert first and first[0].bus == "can0" and first[0].duration == 20 and first[0].record.suffix == ".blf"
    assert first[0].config == Path("/etc/vccs-hil/daemon.yaml")


def test_readme_config_edit_gives_a_can0_config(readme: str, tmp_path: Path) -> None:
    """The README's sed, applied to the shipped config next to a copy of the DBC: a loadable rig config."""
    m = re.search(r"^sed ((?:-e '[^']*' )+)\\\n\s+/opt/vccs-hil/config/daemon\.yaml > /etc/vccs-hil/daemon\.yaml$",
                  readme, flags=re.M)
    assert m, "the config step's sed line is not where this test looks for it"
    expressions = re.findall(r"-e '([^']*)'", m.group(1))
    shutil.copy(DBC, tmp_path / "vccs.dbc")
    target = tmp_path / "daemon.yaml"
    if shutil.which("sed"):
        sed = subprocess.run(["sed", *[a for e in expressions for a in ("-e", e)], str(DEFAULT_DAEMON_CONFIG)],
                             capture_output=True, text=True, check=True, timeout=10)
        target.write_text(sed.stdout)
    else:  # the same substitutions: s|^key: .*|key: value|
        text = DEFAULT_DAEMON_CONFIG.read_text()
        for e in expressions:
            _, pattern, repl, _ = e.split("|")
            text, n = re.subn(pattern, repl, text, flags=re.M)
        target.write_text(text)
    edited = target.read_text()
    for e in expressions:  # each expression changed exactly one line of the shipped file
        key = e.split("|")[1].lstrip("^").split(":")[0]
        assert len(re.findall(rf"^{key}:", edited, flags=re.M)) == 1, f"`{key}:` should be one top-level line"
    cfg = load_daemon_config(target)
    assert cfg.bus == {"interface": "socketcan", "channel": "can0"}
    assert cfg.dbc_path == (tmp_path / "vccs.dbc").resolve()
    # The README's no-bus check of the installed file, on this copy.
    check = re.search(r"^/opt/vccs-hil/\.venv/bin/python -c '([^']*)' /etc/vccs-hil/daemon\.yaml$", readme, flags=re.M)
    assert check, "the config check line is not where this test looks for it"
    out = subprocess.run([sys.executable, "-c", check.group(1), str(target)], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[:2] == ["{'interface':", "'socketcan',"] and "ardsc paper" in out.stdout


def polarity_snippet(readme: str) -> tuple[str, list[str]]:
    m = re.search(r"\"\$PY\" -c '\n(.*?)\n' (\S+) (\S+) > /tmp/polarity\.frames", readme, flags=re.S)
    assert m, "the polarity check's python snippet is not where this test looks for it"
    assert m.group(2) == "/etc/vccs-hil/vccs.dbc"
    return m.group(1), [m.group(3)]


def test_readme_polarity_frames_pass_the_amplifiers_e2e_check(readme: str) -> None:
    code, (volts,) = polarity_snippet(readme)
    assert 0 < float(volts) <= 0.5, "a small command for the polarity check"
    out = subprocess.run([sys.executable, "-c", code, str(DBC), volts], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    lines = out.stdout.split()
    assert len(lines) == 17 and all(re.fullmatch(r"[0-9A-F]{3}#[0-9A-F]{16}", f) for f in lines), lines
    amp = Codec(DBC)  # the receiving side: CRC, alive counter, DBC ranges
    assert all(int(f.split("#")[0], 16) == amp.frame_id("ValveCommand") for f in lines)

    def receive(f: str):
        import can
        frame_id, data = f.split("#")
        return amp.decode(can.Message(arbitration_id=int(frame_id, 16), is_extended_id=False, data=bytes.fromhex(data)))

    go, stop = lines[:16], lines[16]
    for _ in range(3):  # the README's loop repeats the sixteen frames, then sends STOP
        for f in go:
            decoded = receive(f)
            assert decoded is not None, f"{f} rejected: {amp.rejected}"
            assert decoded[1]["Enable"] == 1 and decoded[1]["SpoolCommand"] == pytest.approx(float(volts))
    decoded = receive(stop)
    assert decoded is not None, f"STOP {stop} rejected: {amp.rejected}"
    assert decoded[1]["Enable"] == 0 and decoded[1]["SpoolCommand"] == 0.0
    assert not amp.rejected
    loop = next(line for block in readme_code_blocks(readme) for line in block.splitlines() if "cansend can0" in line)
    assert re.search(r"for f in \$GO; do cansend can0 \"\$f\"; sleep 0\.00\d; done; done; cansend can0 \"\$STOP\"$", loop), \
        "the cansend loop: GO frames a few ms apart (inside the amplifier's 20 ms timeout), then STOP"


def test_readme_polarity_snippet_refuses_a_large_command(readme: str) -> None:
    code, _ = polarity_snippet(readme)
    out = subprocess.run([sys.executable, "-c", code, str(DBC), "5"], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode != 0 and not out.stdout


def test_readme_uses_the_daemon_listen_only_mode(readme: str) -> None:
    """Section 4 uses `hil run --listen-only`, which must exist with that name."""
    sub = next(a for a in build_parser()._actions if getattr(a, "choices", None) and "run" in a.choices)
    run_options = [o for a in sub.choices["run"]._actions for o in a.option_strings]
    assert "--listen-only" in run_options
    assert "hil run --config /etc/vccs-hil/daemon.yaml --bus can0 --listen-only" in readme
    assert "transmits nothing at all" in readme


def test_readme_and_unit_agree_on_paths(readme: str, unit: dict) -> None:
    line = unit["Service"]["ExecStart"][0]
    args = parse_hil(hil_args(line))
    for path in ("/usr/local/bin/hil", str(args.config), "/etc/vccs-hil/vccs.dbc", "/var/log/vccs-hil",
                 "/opt/vccs-hil/.venv"):
        assert path in readme, f"{path} (deploy/vccs-hil.service) is not in deploy/README.md"
    for name in ("vccs-hil.service", "can0.network", "can0-setup.service"):
        assert f"/opt/vccs-hil/deploy/{name}" in readme, f"the README does not install deploy/{name}"
