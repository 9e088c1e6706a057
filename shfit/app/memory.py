"""Resident memory of this process: now, at its peak, and while a block of work runs.

`peak_during` measures the peak resident set size (RSS) of a block, such as one stage
of a run (``stages.<name>.peak_rss_bytes`` in ``metrics.json``). On Linux it resets the
kernel's high-water mark (``VmHWM``, by writing ``5`` to ``/proc/self/clear_refs``) at
the start of the block and reads it at the end, so the peak is exact, not a sample; a
background thread also samples ``VmRSS`` every ``interval`` seconds, which is what is
left where the reset is not allowed. Elsewhere (no ``/proc``) the peak is the process's
lifetime maximum (``resource.getrusage``), an upper bound of the block's, and says so
(``exact=False``).

`available_bytes` is the memory a run may use: the cgroup's limit less its usage where
one is set (a container), else ``MemAvailable`` of ``/proc/meminfo``.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import sys
import threading
from pathlib import Path

__all__ = ["rss_bytes", "peak_rss_bytes", "reset_peak", "peak_during", "Peak",
           "available_bytes"]

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _status_kb(key: str) -> int | None:
    try:
        with open(_STATUS) as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _lifetime_peak() -> int:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) if sys.platform == "darwin" else int(r) * 1024


def rss_bytes() -> int | None:
    """The resident set size now (bytes), or None where ``/proc`` is absent."""
    kb = _status_kb("VmRSS:")
    return None if kb is None else kb * 1024


def peak_rss_bytes() -> int:
    """The peak RSS since the last `reset_peak` (Linux), else over the process's life."""
    kb = _status_kb("VmHWM:")
    return _lifetime_peak() if kb is None else kb * 1024


def reset_peak() -> bool:
    """Reset the kernel's RSS high-water mark to the RSS now; False where not allowed."""
    try:
        with open(_CLEAR_REFS, "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@dataclasses.dataclass(eq=False)
class Peak:
    """The peak RSS of a `peak_during` block: ``bytes`` (set when the block ends) and
    ``exact`` (the kernel's high-water mark over exactly the block). Compared by identity:
    two nested blocks often share their peak, and each must leave the list of open blocks
    as itself."""

    bytes: int = 0
    exact: bool = False


class peak_during:  # noqa: N801 (used as a context manager, like contextlib's)
    """``with peak_during() as p: ...`` then ``p.bytes``: the block's peak RSS (module
    docstring). Blocks nest: an outer block's peak is at least its inner blocks'."""

    _open: list[Peak] = []

    def __init__(self, interval: float = 0.02):
        self.interval = interval
        self.peak = Peak()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sampled = 0

    def _sample(self):
        while not self._stop.wait(self.interval):
            now = rss_bytes() or 0
            self._sampled = max(self._sampled, now)

    def __enter__(self) -> Peak:
        # an enclosing block loses the high-water mark it had so far on a reset: fold it
        # into that block's peak first
        hwm = peak_rss_bytes()
        for outer in self._open:
            outer.bytes = max(outer.bytes, hwm)
        self.peak.exact = reset_peak()
        self._sampled = rss_bytes() or 0
        if rss_bytes() is not None:
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        self._open.append(self.peak)
        return self.peak

    def so_far(self) -> int:
        """The open block's peak RSS until now (bytes), without ending it: what a
        record written inside the block (``metrics.json`` in the write stage) can hold."""
        return max(self.peak.bytes, self._sampled, rss_bytes() or 0,
                   peak_rss_bytes() if self.peak.exact else 0)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self._open.remove(self.peak)
        hwm = peak_rss_bytes()
        self.peak.bytes = max(self.peak.bytes, self._sampled, hwm)
        for outer in self._open:
            outer.bytes = max(outer.bytes, self.peak.bytes)


def _cgroup_free() -> int | None:
    """The cgroup (v2, then v1) memory limit less its usage, or None without a limit."""
    pairs = (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
             ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
              "/sys/fs/cgroup/memory/memory.usage_in_bytes"))
    for limit_path, usage_path in pairs:
        try:
            limit = Path(limit_path).read_text().strip()
            usage = int(Path(usage_path).read_text().strip())
        except (OSError, ValueError):
            continue
        if limit == "max" or int(limit) >= 1 << 60:
            return None
        return max(0, int(limit) - usage)
    return None


def available_bytes() -> int | None:
    """The memory this process may still take (bytes): the cgroup's free memory where a
    limit is set, else ``MemAvailable`` (the smaller where both are); None where neither
    can be read."""
    meminfo = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    meminfo = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if meminfo is None and hasattr(os, "sysconf"):
        try:
            meminfo = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError):
            meminfo = None
    cg = _cgroup_free()
    vals = [v for v in (meminfo, cg) if v is not None]
    return min(vals) if vals else None
