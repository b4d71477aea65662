"""How many CPU cores are free right now, so a job sizes its thread pools to them.

A torch step on a 2-core machine slows about tenfold when its two intra-op threads share the cores with
another busy process (each thread waits for the other at every op's barrier). Counting the cores that
are idle, rather than the cores that exist, keeps `chi0 train` and the recipe's workers at full speed
beside another job. No library reports this without a dependency (psutil's `cpu_percent` does the same
two reads of /proc/stat), so it is two reads of /proc/stat here.
"""

from __future__ import annotations

import os
import time


def _busy_idle() -> tuple[int, int] | None:
    try:
        with open("/proc/stat", encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu":
        return None
    ticks = [int(x) for x in fields[1:]]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    return sum(ticks[:8]) - idle, idle


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def free_cores(sample_s: float = 0.25) -> int:
    """Usable cores minus those other processes kept busy over a short sample (at least 1).

    Call it before this process starts its own work: what it measures is everything running now.
    Where /proc/stat is unavailable it trusts the affinity mask.
    """
    cores = usable_cores()
    first = _busy_idle()
    if first is None:
        return cores
    time.sleep(sample_s)
    second = _busy_idle()
    if second is None:
        return cores
    busy, idle = second[0] - first[0], second[1] - first[1]
    total = busy + idle
    if total <= 0:
        return cores
    machine = os.cpu_count() or cores
    busy_cores = busy / total * machine
    return max(1, min(cores, round(cores - busy_cores)))
