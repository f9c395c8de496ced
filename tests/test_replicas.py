"""Several service processes on one Redis (issue 13), as real processes on one machine: an
object registered on one replica is served by another; a replica killed mid-stream loses only
its own stream and the project's client resumes it on the next; Redis, run with the compose
file's configuration, keeps registered objects across a restart."""

import logging
import signal
import threading

import numpy as np
import pytest

from interdiff_client import Client, read_omomo
from interdiff_client.forecast import Forecast
from tests.servers import ROOT, RedisServer, Service

TAKE = "omomo/sequences/sub8_largebox_000.pt"
MESH = "omomo/objects/largebox/largebox.obj"


@pytest.fixture(scope="module")
def past(data_root):
    return read_omomo(data_root / TAKE, start=60)


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, redis_url):
    tmp = tmp_path_factory.mktemp("replicas")
    started = [Service(tmp / name, INTERDIFF_REDIS_URL=redis_url) for name in ("a", "b")]
    yield [s.wait_ready() for s in started]
    for s in started:
        s.stop()


def test_an_object_registered_on_one_replica_is_served_by_another(replicas, data_root, past):
    a, b = replicas
    with Client(a.url) as on_a, Client(b.grpc_target, transport="grpc") as on_b:
        summary = on_a.register_object(data_root / MESH)
        assert on_b.get_object(summary["object_id"]) == summary
        f = on_b.predict(past, summary["object_id"], horizon=30, steps=3)
    assert f.joints.shape == (1, 30, 22, 3)


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_a_replica_killed_mid_stream_is_resumed_on_the_next(tmp_path, redis_url, past,
                                                             transport, caplog):
    address = (lambda s: s.url) if transport == "http" else (lambda s: s.grpc_target)
    doomed = Service(tmp_path / "doomed", INTERDIFF_REDIS_URL=redis_url).wait_ready()
    other = Service(tmp_path / "other", INTERDIFF_REDIS_URL=redis_url).wait_ready()
    try:
        with Client([address(doomed), address(other)], transport=transport,
                    backoff=0.1) as c, Client(other.url) as bystander:
            obj = c.register_object(np.eye(4, 3) * 0.3)["object_id"]
            # A stream of the other replica's own, running across the kill.
            theirs: list = []
            watcher = threading.Thread(target=lambda: theirs.extend(bystander.stream(
                past, obj, horizon=150, samples=2, steps=40)))
            # No correction: guidance's thresholds (a hand within reach of the object is
            # carried with it, a point within the margin pushed) turn a rounding-sized
            # difference into a millimetre one now and then (1.0-1.5 mm at one wrist on an AMD
            # EPYC, session 22); and a resumed request that lost its options would get the
            # default correction, which this then tells apart.
            kw = {"horizon": 150, "samples": 2, "steps": 40, "seed": 5, "correction": "none"}
            stream = c.stream(past, obj, **kw)
            got = []
            with caplog.at_level(logging.INFO, "interdiff_client.client"):
                for w in stream:
                    got.append(w)
                    if len(got) == 1:
                        watcher.start()
                        doomed.proc.send_signal(signal.SIGKILL)  # mid-stream, no drain
            watcher.join()
            assert any("resuming the stream" in r.message for r in caplog.records)
            assert [w.index for w in got] == list(range(6))  # each window once, in order
            assert sum(w.frames for w in got) == 150 and stream.summary["seed"] == 5
            # The resumed windows are the ones the surviving replica computes for that seed:
            # to rounding, for they ran batched with the bystander's rows and these alone, and
            # a CPU's matrix kernels round a row by the batch's size (six windows of 40 steps
            # carry that to 0.1-0.3 mm on an AMD EPYC, under 0.1 mm on the Intel Xeon before).
            # A wrong hand-off (another seed, or the past misplaced) is centimetres off.
            again = Forecast.from_windows(list(c.stream(past, obj, **kw)), {})
            whole = Forecast.from_windows(got, stream.summary)
            np.testing.assert_allclose(whole.joints[:, 25:], again.joints[:, 25:], atol=1e-3)
            wrong = Forecast.from_windows(list(c.stream(past, obj, **{**kw, "seed": 6})), {})
            assert np.abs(wrong.joints[:, 25:] - again.joints[:, 25:]).max() > 1e-2
            assert sum(w.frames for w in theirs) == 150  # the other replica's stream: whole
    finally:
        doomed.stop()
        other.stop()


def test_registered_objects_survive_a_redis_restart(tmp_path, data_root, past):
    """Redis run with docker/redis.conf (append-only file, snapshots) and a password, as
    compose runs it: stopped and started again on the same data, it still holds the object,
    and a service that never saw the object serves it."""
    data = tmp_path / "redis-data"
    data.mkdir()
    conf = ROOT / "docker" / "redis.conf"
    redis = RedisServer(config=conf, data_dir=data, password="pw-for-tests").start()
    first = Service(tmp_path / "first", INTERDIFF_REDIS_URL=redis.url).wait_ready()
    try:
        with Client(first.url) as c:
            summary = c.register_object(data_root / MESH)
    finally:
        first.stop()
    redis.stop()
    assert any(data.rglob("*.aof")) or any(data.rglob("*.rdb"))
    again = RedisServer(redis.port, config=conf, data_dir=data, password="pw-for-tests").start()
    second = Service(tmp_path / "second", INTERDIFF_REDIS_URL=again.url).wait_ready()
    try:
        with Client(second.url) as c:
            assert c.get_object(summary["object_id"]) == summary
            assert c.predict(past, summary["object_id"], horizon=10, steps=2).frames == 10
    finally:
        second.stop()
        again.stop()
