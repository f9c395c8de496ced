import os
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


@pytest.fixture(scope="session")
def redis_url():
    """A Redis the tests own: a private redis-server on a free port, started here and stopped
    after the session, so no test touches (or flushes) a Redis it did not start.
    INTERDIFF_TEST_REDIS_URL points the tests at another throwaway instance instead."""
    url = os.environ.get("INTERDIFF_TEST_REDIS_URL")
    if url:
        yield url
        return
    from tests.servers import RedisServer

    server = RedisServer().start()
    yield server.url
    server.stop()
