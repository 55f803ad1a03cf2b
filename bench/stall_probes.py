"""Machine-stall probes for the benchmarks: one process per CPU, pinned to it, under SCHED_RR
above the device loops where permitted, waking every millisecond and noting when it is more
than 5 ms late.

When every probe is late at once the whole machine stood still (a virtual machine paused by
its host, say); when one is, that CPU ran nothing else of priority (its kernel busy, or its
vCPU not running). No process of the server could have kept a deadline through either, so
the benchmarks count the late chunks that fall in such a stall apart from the rest.

    python bench/stall_probes.py CPU SECONDS OUT      (one probe; start_probes starts them)
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

#: The probes' priority: above the device loops (EXOTUNE_SESSION_RT_PRIORITY, 10).
PROBE_PRIORITY = 50
PROBE_PERIOD_S = 0.001
#: A probe wake-up this late is a stall (the loops' own deadline).
PROBE_LATE_S = 0.005


def probe(cpu: int, seconds: float, out: str) -> None:
    """The probe process: its wake-ups later than PROBE_LATE_S, as (monotonic time of the
    missed wake-up, lateness in ms) lines in ``out``; the first line says if it ran at
    real-time priority."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(PROBE_PRIORITY))
        realtime = True
    except PermissionError:
        realtime = False
    stalls: list[tuple[float, float]] = []
    t = time.monotonic()
    end = t + seconds
    while t < end:
        t += PROBE_PERIOD_S
        wait = t - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        late = time.monotonic() - t
        if late > PROBE_LATE_S:
            stalls.append((t, late * 1e3))
            t = time.monotonic()
    Path(out).write_text(f"realtime {int(realtime)}\n" +
                         "".join(f"{m:.6f} {ms:.3f}\n" for m, ms in stalls))


def start_probes(where: str, seconds: float) -> list[tuple[subprocess.Popen[bytes], Path]]:
    probes = []
    for cpu in sorted(os.sched_getaffinity(0)):
        out = Path(where) / f"probe{cpu}.txt"
        probes.append((subprocess.Popen([sys.executable, __file__, str(cpu),
                                         str(seconds), str(out)]), out))
    return probes


def machine_stalls(probes: list[tuple[subprocess.Popen[bytes], Path]]
                   ) -> tuple[list[tuple[float, float]], list[tuple[float, float]], bool]:
    """The intervals in which every probe was stalled at once, those in which any one was,
    and whether every probe ran at real-time priority (a normal-priority probe is also late
    when merely busy). A stall of one CPU matters too: the thread holding the interpreter
    lock may be the one on it, and then every loop waits."""
    per_cpu: list[list[tuple[float, float]]] = []
    realtime = True
    for proc, out in probes:
        proc.wait(30)
        first, *rest = out.read_text().splitlines()
        realtime &= first == "realtime 1"
        per_cpu.append([(float(m), float(m) + float(ms) / 1e3)
                        for m, ms in (line.split() for line in rest)])
    common = per_cpu[0] if per_cpu else []
    for other in per_cpu[1:]:
        common = [(max(a0, b0), min(a1, b1)) for a0, a1 in common for b0, b1 in other
                  if max(a0, b0) < min(a1, b1)]
    return common, sorted(i for cpu in per_cpu for i in cpu), realtime


def late_within(events: list[tuple[float, float]], spans: list[tuple[float, float]]) -> int:
    """How many late chunks, as (monotonic time the chunk started, lateness in ms), waited
    through one of ``spans``: a chunk waited from (its start - lateness) to its start (1 ms
    of slack: the probes wake once a millisecond)."""
    return sum(1 for m, ms in events
               if any(m - ms / 1e3 < b + 0.001 and a - 0.001 < m for a, b in spans))


if __name__ == "__main__":
    probe(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3])
