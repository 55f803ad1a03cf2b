"""How often this machine stalls with nothing of ours running: the stall probes alone.

The device benchmarks count late chunks that fall in a stall of the whole machine or of one
CPU apart from the rest; this shows whether such stalls come from the machine itself (a
virtual machine's vCPUs not scheduled by its host) rather than from the load the benchmarks
put on it. Bounded: it runs --seconds and stops.

    python bench/bench_idle_stalls.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from datetime import UTC, datetime

from proc_cpu import steal_seconds
from stall_probes import machine_stalls, start_probes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="exotune-stalls-") as where:
        steal0, t0 = steal_seconds(), time.monotonic()
        probes = start_probes(where, args.seconds)
        time.sleep(args.seconds + 1.0)
        stalls, cpu_stalls, realtime = machine_stalls(probes)
        elapsed = time.monotonic() - t0
        steal1 = steal_seconds()
    ms = sorted(1e3 * (b - a) for a, b in stalls)
    cms = sorted(1e3 * (b - a) for a, b in cpu_stalls)
    res = {"seconds": args.seconds, "probes_realtime": realtime, "load_before": load0,
           "machine_stalls": len(ms), "machine_stall_max_ms": max(ms, default=0.0),
           "machine_stalled_ms_per_min": 60 * sum(ms) / args.seconds,
           "cpu_stalls": len(cms), "cpu_stall_max_ms": max(cms, default=0.0),
           "steal_ms_per_s": {k: round(1e3 * (v - steal0.get(k, 0.0)) / elapsed, 2)
                              for k, v in steal1.items()}}
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"# bench_idle_stalls {now}, {platform.node() or 'this machine'}, "
          f"{os.cpu_count()} CPUs: the probes alone for {args.seconds:g} s\n")
    print("| measurement | value |\n|---|---|")
    print(f"| probes under SCHED_RR | {'yes' if realtime else 'no (not permitted)'} |")
    print(f"| machine stalls (every CPU's probe > 5 ms late at once) | {len(ms)}, longest "
          f"{res['machine_stall_max_ms']:.1f} ms |")
    print(f"| stalls of one CPU (its probe > 5 ms late) | {len(cms)}, longest "
          f"{res['cpu_stall_max_ms']:.1f} ms |")
    steal = ", ".join(f"{k} {v:.2f}" for k, v in res["steal_ms_per_s"].items())
    print(f"| CPU time stolen by the hypervisor (/proc/stat steal) | {steal} ms per s |")
    print(f"| load average (1 min) before | {load0:.2f} |")
    print("\n" + json.dumps(res))


if __name__ == "__main__":
    main()
