from pathlib import Path

import pytest

from model.data import default_data_root

DATA = default_data_root()


@pytest.fixture(scope="session")
def data_root() -> Path:
    if not (DATA / "omomo" / "sequences").exists():
        pytest.skip(f"shared data folder not found at {DATA}")
    return DATA

import torch  # noqa: E402

# Tests are small; one thread avoids oversubscribing the 2 cores with server subprocesses.
torch.set_num_threads(1)
