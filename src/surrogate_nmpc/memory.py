"""Memory, the one platform module that reads it: how much this process may use (the host's, or less
where a container or batch job limits its control group) and how much a process holds (resident,
peak). Read by every size check before a build (`sizes`, ECE-RS's Hessian guard), the bench's memory
watch and the run summary; each probe says None (or 0) where its platform has no such source, so the
package imports and runs where `resource` or /proc do not exist."""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: (limit, usage) files of a control group: cgroup v2, then v1
CGROUP_FILES = (
    ("memory.max", "memory.current"),
    ("memory/memory.limit_in_bytes", "memory/memory.usage_in_bytes"),
)


def physical_memory_bytes() -> float | None:
    """The machine's physical memory, None where the platform does not say."""
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def cgroup_memory(root: str = "/sys/fs/cgroup") -> tuple[float, float] | None:
    """(limit, usage) in bytes of this process's control group, None where it has no limit."""
    for limit_file, usage_file in CGROUP_FILES:
        try:
            limit = Path(root, limit_file).read_text().strip()
            if limit == "max" or int(limit) >= 2**60:  # no limit (v1 writes a huge number)
                return None
            return float(int(limit)), float(int(Path(root, usage_file).read_text().strip()))
        except (OSError, ValueError):
            continue
    return None


def cgroup_memory_left(root: str = "/sys/fs/cgroup") -> float | None:
    """The memory limit of this process's control group less its usage, None where there is no limit."""
    group = cgroup_memory(root)
    return None if group is None else max(group[0] - group[1], 0.0)


def memory_limit_bytes() -> float | None:
    """All the memory this process's group may hold: the control group's limit where one is set, else
    the physical memory (the smaller of the two); None where the platform says nothing."""
    group, host = cgroup_memory(), physical_memory_bytes()
    limits = [v for v in (None if group is None else group[0], host) if v is not None]
    return min(limits) if limits else None


def available_memory_bytes() -> float | None:
    """Memory a new allocation can have now: MemAvailable from /proc/meminfo (else the physical memory),
    or less where a container or batch job limits this process's control group (cgroup v2 memory.max,
    v1 memory.limit_in_bytes, less what the group uses); None where the platform says nothing."""
    host = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    host = int(line.split()[1]) * 1024.0
    except (OSError, ValueError, IndexError):
        pass
    if host is None:
        host = physical_memory_bytes()
    group = cgroup_memory_left()
    return group if host is None else host if group is None else min(host, group)


def resident_mb(pid: int) -> float | None:
    """A process's resident memory in MiB, from /proc (None where there is no /proc, or it has ended)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, in MiB (ru_maxrss is KiB on Linux, bytes on macOS);
    None where the platform has no `resource` module (Windows)."""
    try:
        import resource
    except ImportError:
        return None
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10
