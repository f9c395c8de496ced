"""Named sections of the forecast's code, timed only while someone collects them.

``with section("denoiser"): ...`` costs one check when nothing collects; inside
``collect()`` each section adds its wall time to the totals (the service runs all of them
on its torch thread). ``bench/window_profile.py`` prints the breakdown.
The torch profiler would attribute the same time, but it adds more to each small operation
than this code's operations cost (a window took 3-4x as long under it).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

_totals: defaultdict[str, float] | None = None


@contextmanager
def section(name: str) -> Iterator[None]:
    if _totals is None:
        yield
        return
    t0 = time.perf_counter()
    try:
        yield
    finally:
        _totals[name] += time.perf_counter() - t0


@contextmanager
def collect() -> Iterator[dict[str, float]]:
    """Seconds per section while the block runs (the dict is filled as they finish)."""
    global _totals
    totals: defaultdict[str, float] = defaultdict(float)
    _totals = totals
    try:
        yield totals
    finally:
        _totals = None
