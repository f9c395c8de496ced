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
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack, contextmanager

_totals: defaultdict[str, float] | None = None
# Context-manager factories entered around every section (the service's tracing spans).
_observers: list[Callable[[str], AbstractContextManager]] = []


def observe(factory: Callable[[str], AbstractContextManager]) -> None:
    """Enter ``factory(name)`` around every section from now on."""
    _observers.append(factory)


@contextmanager
def section(name: str) -> Iterator[None]:
    if _totals is None and not _observers:
        yield
        return
    t0 = time.perf_counter()
    with ExitStack() as stack:
        for factory in _observers:
            stack.enter_context(factory(name))
        try:
            yield
        finally:
            if _totals is not None:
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
