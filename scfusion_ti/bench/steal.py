"""The share of this machine's CPU time the hypervisor took while a benchmark ran ("steal", Linux's
/proc/stat), so that a reader can tell a slow run on an oversubscribed VM from a slow program. The
benchmarks' ratios compare systems on the same frames in the same process and are robust to it;
absolute times and thread speed-ups are not.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

PROC_STAT = Path("/proc/stat")
_STEAL_FIELD = 7  # user nice system idle iowait irq softirq steal ...


def cpu_times(proc_stat: Path = PROC_STAT) -> Optional[tuple[int, int]]:
    """(all CPU time, stolen time) in clock ticks since boot, summed over CPUs; None where the
    kernel does not report steal (not Linux, or an old kernel)."""
    try:
        first = proc_stat.read_text().splitlines()[0].split()
    except (OSError, IndexError):
        return None
    if not first or first[0] != "cpu" or len(first) <= _STEAL_FIELD + 1:
        return None
    ticks = [int(value) for value in first[1:]]
    # guest and guest_nice (fields 9, 10) are already counted in user and nice.
    return sum(ticks[:_STEAL_FIELD + 1]), ticks[_STEAL_FIELD]


def steal_percent(before: Optional[tuple[int, int]], after: Optional[tuple[int, int]]) -> Optional[float]:
    """The stolen share of the CPU time between two cpu_times() readings, in percent (None if unknown)."""
    if before is None or after is None or after[0] <= before[0]:
        return None
    return 100.0 * (after[1] - before[1]) / (after[0] - before[0])
