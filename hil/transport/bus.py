"""Opening the CAN bus from a profile: ``can.Bus(**profile)``, nothing else knows the interface.

A profile is a mapping of python-can ``Bus`` keyword arguments, shipped as
``config/bus/NAME.yaml``.  Where a profile leaves ``interface`` or ``channel``
unset, python-can's own conventions (CAN_INTERFACE / CAN_CHANNEL, ~/.canrc)
apply.  Each side installs receive filters for exactly the IDs it reads; on
IP multicast, which loops every datagram back to its sender, those filters
also drop the side's own frames.

Two interfaces speak IP multicast (the same datagrams, interoperable):
python-can's ``udp_multicast`` and our ``hil_udp_multicast``
(:mod:`hil.transport.udp_multicast.bus`: a kernel socket filter drops unwanted datagrams before
they are unpacked, as SocketCAN's CAN_RAW_FILTER does, and a lean per-frame
path).  :func:`is_ip_multicast` is the one test for both: such a bus must run
in a private network namespace with hop_limit 0.  :func:`open_bus` builds
``hil_udp_multicast`` itself, so it works whether or not the package (and with
it the python-can entry point) is installed.
"""
from __future__ import annotations

import socket
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import can

from hil.transport.udp_multicast import bus as udp_bus
from hil.resources import CONFIG_DIR
from hil.schema import ConfigError, Raw, load_yaml
from hil.transport.udp_multicast.kernel_filter import EXTENDED_MASK, STANDARD_MASK
from hil.errors import BusError

__all__ = ["IP_MULTICAST_INTERFACES", "PROFILE_DIR", "is_ip_multicast", "only_loopback", "open_bus",
           "profile_names", "resolve_profile"]

PROFILE_DIR = CONFIG_DIR / "bus"
#: The interfaces whose bus is IP multicast on a UDP socket.
IP_MULTICAST_INTERFACES = frozenset(("udp_multicast", udp_bus.INTERFACE))


def is_ip_multicast(profile: Mapping[str, Any]) -> bool:
    """Whether a bus profile sends IP multicast (network rule: a private network namespace, hop_limit 0)."""
    return profile.get("interface") in IP_MULTICAST_INTERFACES


def profile_names() -> list[str]:
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


def resolve_profile(value: Any, file: str | Path, key: str = "bus") -> dict[str, Any]:
    """A bus profile from a config value: a shipped profile name, a YAML path, or an inline mapping."""
    if isinstance(value, str):
        path = PROFILE_DIR / f"{value}.yaml"
        if not path.exists():
            path = (Path(file).parent / value) if not Path(value).is_absolute() else Path(value)
        if not path.exists() or path.suffix not in (".yaml", ".yml"):
            raise ConfigError(file, key, "a bus profile name (" + ", ".join(profile_names()) + ") or a YAML file", value)
        profile = load_yaml(path) if path.read_text().strip() not in ("{}", "") else {}
        source: str | Path = path
    elif isinstance(value, Mapping):
        profile, source = dict(value), file
    else:
        raise ConfigError(file, key, "a bus profile name or a mapping of can.Bus arguments", value)
    for name, arg in profile.items():  # can.Bus takes scalars from a file; a nested value is a mistake (or a bomb)
        if not isinstance(name, str) or not (arg is None or isinstance(arg, (str, int, float, bool))) \
                or (isinstance(arg, str) and len(arg) > 256):
            raise ConfigError(source, f"{key}.{name}", "a can.Bus argument: a number, a string (at most 256 "
                              "characters), true, false or null", arg)
    interface = profile.get("interface")
    known = can.interfaces.VALID_INTERFACES | {udp_bus.INTERFACE}
    if interface is not None and interface not in known:
        raise ConfigError(source, f"{key}.interface", "a python-can interface (" + ", ".join(sorted(known)) + ")",
                          interface)
    if interface == udp_bus.INTERFACE and (unknown := sorted(set(profile) - {"interface", *udp_bus.PROFILE_KEYS})):
        raise ConfigError(source, f"{key}.{unknown[0]}", "one of the known keys (interface, " +
                          ", ".join(udp_bus.PROFILE_KEYS) + ")", Raw("an unknown key"))
    if is_ip_multicast(profile) and profile.get("hop_limit") != 0:
        raise ConfigError(source, f"{key}.hop_limit", f"0 ({interface} datagrams must not leave this host)",
                          profile.get("hop_limit"))
    return profile


def only_loopback() -> bool:
    """True when this process sees no network interface but loopback (a private network namespace)."""
    try:  # asks the kernel for this process's namespace (/sys/class/net shows the mounter's)
        return {name for _, name in socket.if_nameindex()} <= {"lo"}
    except OSError:
        return False


def open_bus(profile: Mapping[str, Any], receive: Iterable[tuple[int, bool]]) -> can.BusABC:
    """Open ``can.Bus(**profile)`` with receive filters for the (arbitration ID, extended) pairs in ``receive``."""
    receive_list = list(receive)
    filters = [{"can_id": can_id, "can_mask": EXTENDED_MASK if ext else STANDARD_MASK, "extended": ext}
               for can_id, ext in receive_list]
    kwargs = dict(profile)
    if is_ip_multicast(kwargs) and not only_loopback():
        raise BusError(f"{kwargs['interface']} sends IP multicast: run it only inside a private network namespace "
                       "with loopback alone (hil demo makes one; by hand: unshare -n, then ip link set lo up; "
                       "ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo)")
    try:
        if kwargs.get("interface") == udp_bus.INTERFACE:  # ours: no need for the installed entry point
            del kwargs["interface"]
            bus = udp_bus.UdpMulticastBus(can_filters=filters, **kwargs)
        else:
            bus = can.Bus(can_filters=filters, **kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        raise BusError(f"cannot open the CAN bus {dict(profile) or '(python-can defaults)'}: {exc}") from exc
    _drain(bus)
    return bus


def _drain(bus: can.BusABC, limit: int = 100_000) -> None:
    """Drop what arrived before the filters were set.

    python-can's socketcan binds the socket (which then receives every ID) before it
    sets CAN_RAW_FILTER, and trusts the kernel filter from then on, so frames of any
    ID queued in that window would reach the caller (seen under a cangen flood).
    """
    for _ in range(limit):
        try:
            if bus.recv(timeout=0) is None:
                return
        except (can.CanError, OSError):
            return
