"""The peak of the summed resident memory of a process and all its descendants, for the benchmarks.

A script of this folder loads it by its file (``runpy.run_path``): on ``sys.path`` this folder would shadow
the packages drivers and validation with its own drivers.py and validation.py.
"""

from __future__ import annotations

import contextlib
import threading

import psutil


class PeakMemory:
    """Peak of the summed resident memory [bytes] of this process and all its descendants, sampled every
    ``interval_s``. A sampled peak can miss a spike shorter than the interval; this process's own
    high-water mark (``ru_maxrss``) bounds it from below."""

    def __init__(self, interval_s: float = 0.1):
        self.peak = 0
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def sample() -> int:
        me = psutil.Process()
        total = me.memory_info().rss
        for child in me.children(recursive=True):
            with contextlib.suppress(psutil.Error):  # a child that ended meanwhile
                total += child.memory_info().rss
        return total

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.sample())
            self._stop.wait(self.interval_s)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.sample(), own_high_water())


def own_high_water() -> int:
    """This process's own resident high-water mark [bytes] (Linux reports ``ru_maxrss`` in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
