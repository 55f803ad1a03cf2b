"""CPU time of a server process and of its children (the device host), read from /proc."""

from __future__ import annotations

import os
from pathlib import Path


def _stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()


def cpu_seconds(pid: int) -> float:
    """User plus system CPU seconds of ``pid`` (its threads, not its children)."""
    f = _stat(pid)
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if int(_stat(int(entry))[1]) == pid:
                    out.append(int(entry))
            except (OSError, IndexError, ValueError):
                continue
    return out


def tree_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU seconds of ``pid`` itself ("server") and of its live children together
    ("children": the device host, a rule-check or experiment child)."""
    kids = 0.0
    for child in children(pid):
        try:
            kids += cpu_seconds(child)
        except OSError:
            continue  # ended meanwhile
    return {"server": cpu_seconds(pid), "children": kids}


def steal_seconds() -> dict[str, float]:
    """CPU time the hypervisor gave to someone else, per CPU, since boot (/proc/stat's
    "steal"): while a vCPU is stolen, no thread of this machine runs on it."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    for line in Path("/proc/stat").read_text().splitlines():
        name, *fields = line.split()
        if name.startswith("cpu") and name != "cpu" and len(fields) >= 8:
            out[name] = int(fields[7]) / tick
    return out
