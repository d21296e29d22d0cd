"""The machine facts that explain a loop's lateness: PREEMPT_RT, isolated CPUs, a virtual machine, the CPU.
"""
from __future__ import annotations

import os
from typing import Any

__all__ = ["VM_PRODUCT_NAMES", "cmdline_value", "cpu_flags", "cpu_list", "is_preempt_rt", "is_virtualised",
           "machine_facts"]


#: DMI product names of virtual machines (with the CPU's `hypervisor` flag, the test for a VM)
VM_PRODUCT_NAMES = ("KVM", "QEMU", "VMware", "VirtualBox", "Virtual Machine", "HVM domU", "Standard PC", "Bochs",
                    "Xen", "Google Compute Engine", "BHYVE", "Parallels")


def machine_facts() -> dict[str, Any]:
    """What decides how late a loop wakes up on this machine: kernel, isolated CPUs, CPUs, a VM, RT throttling."""
    uname = os.uname()
    cmdline = _read("/proc/cmdline") or ""
    flags = cpu_flags(_read("/proc/cpuinfo") or "")
    product = _read("/sys/class/dmi/id/product_name")
    rt_runtime = _read("/proc/sys/kernel/sched_rt_runtime_us")
    return {
        "kernel_release": uname.release,
        "kernel_version": uname.version,
        "preempt_rt": is_preempt_rt(uname.version, _read("/sys/kernel/realtime")),
        "isolcpus": cmdline_value(cmdline, "isolcpus"),
        "nohz_full": cmdline_value(cmdline, "nohz_full"),
        "cpus": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)),
        "virtualised": is_virtualised(product, flags),
        "product_name": product,
        "hypervisor_flag": "hypervisor" in flags,
        "sched_rt_runtime_us": int(rt_runtime) if rt_runtime and rt_runtime.lstrip("-").isdigit() else None,
    }


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            return fh.read().strip()
    except OSError:
        return None


def is_preempt_rt(uname_version: str, sys_kernel_realtime: str | None) -> bool:
    """PREEMPT_RT: ``uname -v`` says so, or /sys/kernel/realtime is 1."""
    return "PREEMPT_RT" in uname_version or (sys_kernel_realtime or "").strip() == "1"


def cmdline_value(cmdline: str, key: str) -> str | None:
    """The value of ``key=...`` on the kernel command line (before ``--``: the rest is init's), None if absent."""
    for token in cmdline.split():
        if token == "--":
            break
        name, _, value = token.partition("=")
        if name == key:
            return value
    return None


def cpu_list(value: str | None) -> set[int]:
    """The CPUs of a kernel CPU list such as ``1,3-4`` (flags such as ``domain,managed_irq,`` are skipped)."""
    cpus: set[int] = set()
    for part in (value or "").split(","):
        lo, _, hi = part.partition("-")
        if lo.isdigit() and (hi.isdigit() or not hi):
            cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def cpu_flags(cpuinfo: str) -> set[str]:
    """The flags of the first CPU in /proc/cpuinfo."""
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


def is_virtualised(product_name: str | None, flags: set[str]) -> bool:
    """A VM: the CPU's `hypervisor` flag, or a DMI product name of a hypervisor."""
    return "hypervisor" in flags or any(name.lower() in (product_name or "").lower() for name in VM_PRODUCT_NAMES)
