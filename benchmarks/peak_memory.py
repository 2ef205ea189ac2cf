"""The peak of the summed resident memory of a process and all its descendants, for the benchmarks.

A script of this folder loads it by its file (``runpy.run_path``): on ``sys.path`` this folder would shadow
the packages drivers and validation with its own drivers.py and validation.py.
"""

from __future__ import annotations

import contextlib
import threading

import psutil


class PeakMemory:
    """Peak of the summed resident memory [bytes] of this process and all its descendants (``peak``), and of
    this process alone (``peak_self``), sampled every ``interval_s``. A sampled peak can miss a spike shorter
    than the interval; this process's own high-water mark (``ru_maxrss``) bounds ``peak_self`` from below."""

    def __init__(self, interval_s: float = 0.1):
        self.peak = self.peak_self = 0
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def sample() -> tuple[int, int]:
        """(this process and its descendants, this process) resident bytes now."""
        me = psutil.Process()
        own = total = me.memory_info().rss
        for child in me.children(recursive=True):
            with contextlib.suppress(psutil.Error):  # a child that ended meanwhile
                total += child.memory_info().rss
        return total, own

    def _take(self) -> None:
        total, own = self.sample()
        self.peak, self.peak_self = max(self.peak, total), max(self.peak_self, own)

    def _run(self):
        while not self._stop.is_set():
            self._take()
            self._stop.wait(self.interval_s)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._take()
        self.peak_self = max(self.peak_self, own_high_water())
        self.peak = max(self.peak, self.peak_self)


def own_high_water() -> int:
    """This process's own resident high-water mark [bytes] (Linux reports ``ru_maxrss`` in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
