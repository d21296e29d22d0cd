"""A private network namespace with loopback alone, for everything that uses IP multicast.

The udp_multicast profiles (interfaces hil_udp_multicast and python-can's
udp_multicast; :func:`hil.transport.bus.is_ip_multicast`) send IP multicast.  The
network rule of this project is that no datagram leaves the machine, so every
run that uses it re-executes itself in a fresh namespace (``unshare -n`` as
root, ``unshare -rn`` otherwise) where only ``lo`` exists, with multicast on
and a route for 224.0.0.0/4.
"""
from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Sequence

from hil.transport.bus import only_loopback

__all__ = ["SETUP", "USAGE", "main", "private_netns_command", "reexec_in_private_netns"]

SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def private_netns_command(argv: Sequence[str]) -> list[str]:
    """The command line that runs ``argv`` inside a new private network namespace."""
    unshare = shutil.which("unshare")
    if unshare is None or shutil.which("ip") is None:
        raise RuntimeError("a private network namespace needs unshare (util-linux) and ip (iproute2)")
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return [unshare, flags, "sh", "-c", SETUP + ' && exec "$@"', "hil-netns", *argv]


def reexec_in_private_netns() -> None:
    """Replace this process with itself inside a private network namespace, unless it already is in one."""
    if only_loopback():
        return
    argv = [sys.executable, *sys.orig_argv[1:]] if hasattr(sys, "orig_argv") else [sys.executable, *sys.argv]
    cmd = private_netns_command(argv)
    os.execv(cmd[0], cmd)


USAGE = """usage: python -m hil.transport.netns CMD [ARG ...]

Run CMD inside a new private network namespace with loopback alone (multicast on, a route for
224.0.0.0/4): IP multicast sent there never leaves the machine. As root: unshare -n; else unshare -rn.

example:
  python -m hil.transport.netns python3 -m pytest -m "not vcan" tests/test_udp_multicast.py
"""


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m hil.transport.netns CMD [ARG ...]``: CMD replaces this process inside a private namespace."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        sys.stdout.write(USAGE)
        raise SystemExit(0 if args else 2)
    cmd = private_netns_command(args)
    os.execv(cmd[0], cmd)


if __name__ == "__main__":
    main()
