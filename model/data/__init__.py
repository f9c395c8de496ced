"""Data sources, each turned into the one ``model.hoi.Sequence`` type, and windows over them."""

from pathlib import Path


class DataError(ValueError):
    """A data file that cannot be read as its format says: names the file and the problem."""


def default_data_root() -> Path:
    """``../shared/data`` next to the project root (the checkout's parent folder)."""
    return Path(__file__).resolve().parents[3] / "shared" / "data"
