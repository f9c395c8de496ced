"""What every benchmark table says about when and where it was measured, and how it is
printed and kept."""

from __future__ import annotations

import os
import platform
from datetime import UTC, datetime
from pathlib import Path


def stamp() -> str:
    """"2026-12-14 08:20 UTC, vm (x86_64, 2 cores)": now, this machine, its usable cores."""
    return (f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()} "
            f"({platform.machine()}, {len(os.sched_getaffinity(0))} cores)")


def emit(text: str, out: Path | None) -> None:
    """Print a table and, given a path, write it there too."""
    print(text)
    if out:
        out.write_text(text)
