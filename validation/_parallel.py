"""Row-block parallelism for the nogil numba kernels.

The kernels release the GIL, so a thread pool gives real parallelism without
numba's ``parallel=True`` (whose compile time would dominate small, quick runs).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def n_workers(n_threads: int | None = None) -> int:
    if n_threads is not None:
        return max(1, int(n_threads))
    return max(1, os.cpu_count() or 1)


def row_blocks(n_rows: int, n_threads: int, min_rows: int) -> list[tuple[int, int]]:
    """Split ``range(n_rows)`` into contiguous blocks, a few per thread.

    More blocks than threads evens out the load; ``min_rows`` bounds the
    per-block start-up cost of the running sums.
    """
    n_blocks = max(1, min(4 * n_threads, n_rows // max(1, min_rows)))
    edges = [round(i * n_rows / n_blocks) for i in range(n_blocks + 1)]
    return [(edges[i], edges[i + 1]) for i in range(n_blocks) if edges[i + 1] > edges[i]]


def run_blocks(fn, blocks, n_threads: int) -> None:
    """Call ``fn(r0, r1)`` for every block, on ``n_threads`` threads."""
    if n_threads <= 1 or len(blocks) <= 1:
        for r0, r1 in blocks:
            fn(r0, r1)
        return
    # numba's compiler lock makes a first call from several threads safe.
    with ThreadPoolExecutor(max_workers=n_threads) as pool:
        for f in [pool.submit(fn, r0, r1) for r0, r1 in blocks]:
            f.result()
