"""The benchmarks' HTTP client: a load generator that leaves the cores to the service.

The service and its benchmark share this machine's two cores, so whatever the clients spend
is taken from the service. httpx spent 10.5-12.4 ms of CPU on one streamed 100-frame
forecast, and 21.6-25.6 ms each under 16 client threads (the GIL's hand-offs): 0.34-0.47 of a
core, about a fifth of the machine, at 16 clients (`docs/bench-serving.md`, session 28). This
client is one keep-alive connection of the standard library's ``http.client`` whose answers
are parsed by orjson: 1.4-2.3 ms a request. ``throughput`` reports the generator's own CPU
beside the rate, so every table says how much of the machine its clients took.
"""

from __future__ import annotations

import http.client
import threading
import time
from collections.abc import Callable
from typing import NamedTuple
from urllib.parse import urlsplit

import orjson


class LoadClient:
    """One keep-alive HTTP/1.1 connection to ``url`` (``http://host:port``)."""

    def __init__(self, url: str, timeout: float = 600.0):
        parts = urlsplit(url)
        self.conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=timeout)

    def __enter__(self) -> LoadClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.conn.close()

    def _send(self, path: str, body: dict) -> http.client.HTTPResponse:
        data = orjson.dumps(body)
        for retry in (False, True):
            try:
                self.conn.request("POST", path, data, {"Content-Type": "application/json"})
                r = self.conn.getresponse()
                break
            except ConnectionError:
                # The server closes a connection idle past its keep-alive (uvicorn: 5 s);
                # the request never reached it, so it is sent again on a new one.
                self.conn.close()
                if retry:
                    raise
        if r.status != 200:
            raise RuntimeError(f"POST {path}: {r.status} {r.read()[:300]!r}")
        return r

    def post(self, path: str, body: dict) -> bytes:
        """POST ``body`` as JSON; the answer's bytes. Raises on any status but 200."""
        return self._send(path, body).read()

    def stream(self, path: str, body: dict) -> tuple[float, float]:
        """POST to a streaming (NDJSON) route and read every line.

        Returns:
            seconds to the first line, seconds to the end. Raises on an error line and on a
            stream that ends without its summary.
        """
        t0 = time.perf_counter()
        first, last = None, None
        for line in self._send(path, body):
            if first is None:
                first = time.perf_counter() - t0
            last = orjson.loads(line)["type"]
            if last == "error":
                raise RuntimeError(line[:300])
        if last != "summary":
            raise RuntimeError(f"POST {path}: the stream ended after {last!r}, not a summary")
        return first or 0.0, time.perf_counter() - t0


class Load(NamedTuple):
    rate: float  # requests per second, all clients together
    generator_cores: float  # the clients' own CPU seconds per second of the run


def throughput(url: str, clients: int, each: int, request: Callable[[LoadClient], object]
               ) -> Load:
    """``clients`` threads, each with its own connection, each sending ``request`` ``each``
    times; a failed request fails the run."""
    failures: list[BaseException] = []

    def client() -> None:
        try:
            with LoadClient(url) as c:
                for _ in range(each):
                    request(c)
        except BaseException as e:  # noqa: BLE001 - raised again below, in the caller
            failures.append(e)

    threads = [threading.Thread(target=client) for _ in range(clients)]
    cpu0, t0 = time.process_time(), time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    if failures:
        raise RuntimeError(f"{len(failures)} of {clients} clients failed") from failures[0]
    return Load(clients * each / wall, cpu / wall)
