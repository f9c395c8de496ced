"""Unit tests of single service classes: the batcher, the registry, the generated code."""

from __future__ import annotations

import filecmp
import threading

import numpy as np
import pytest
import torch

from model.diffusion import sampling
from model.diffusion.schedule import cosine, respace
from model.hoi import FEATURE_DIMS, FUTURE, PAST
from model.nets.denoiser import CONFIGS, Condition, InteractionDenoiser
from model.objects import ObjectAsset
from service import derivation, protogen
from service.batcher import Batcher
from service.derivation import PointCloud
from service.errors import Cancelled, DeadlineExceeded, UnknownObject
from service.registry import DirectoryStore, Registry


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return InteractionDenoiser(CONFIGS["tiny"]).eval()


def _cond(seed: int, b: int = 2) -> Condition:
    g = torch.Generator().manual_seed(seed)
    return Condition(torch.randn(b, PAST, FEATURE_DIMS, generator=g),
                     torch.randn(b, 32, 3, generator=g))


SHAPE = (2, PAST + FUTURE, FEATURE_DIMS)


def _window(net, steps: int, seed: int, threads: list | None = None):
    """A window coroutine over one plain reverse process (its result: the sample's x0);
    ``threads`` records the thread that prepares and finishes it."""
    if threads is not None:
        threads.append(threading.current_thread())
    out = yield sampling.start(net, respace(cosine(), steps), _cond(seed), SHAPE,
                               torch.Generator().manual_seed(seed))
    if threads is not None:
        threads.append(threading.current_thread())
    return out.x0


def test_batched_steps_equal_unbatched(net):
    """Concurrent requests run through shared network calls and get their own answers."""
    b = Batcher(net, max_rows=64, max_wait_s=0.05)
    calls = []
    original = net.decode

    def counting(x, t, m):
        calls.append(x.shape[0])
        return original(x, t, m)

    try:
        net.decode = counting
        results = {}

        where: list[threading.Thread] = []

        def run(k: int, steps: int) -> None:
            results[k] = b.runner()(_window(net, steps, k, where))

        threads = [threading.Thread(target=run, args=(k, 10 + 5 * k)) for k in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        batched_calls = list(calls)
    finally:
        net.decode = original
        b.close()
    assert max(batched_calls) > 2  # at least one call carried rows of several requests
    assert len(batched_calls) < 10 + 15 + 20  # fewer calls than running them one by one
    # Each window was prepared and finished on the batcher's thread, none on its caller's.
    assert {t.name for t in where} == {"torch"} and len(where) == 6
    with torch.no_grad():
        for k in range(3):
            alone = sampling.sample(net, respace(cosine(), 10 + 5 * k), _cond(k), SHAPE,
                                    torch.Generator().manual_seed(k)).x0
            torch.testing.assert_close(results[k], alone, atol=1e-4, rtol=1e-4)


def test_jobs_that_start_together_are_encoded_in_one_call_once(net, monkeypatch):
    """Two windows' first step encodes both conditions in one ``encode_many`` call, their
    later steps reuse it, and each gets the answer it gets alone; a job that does not cache
    its encoding (the published procedure's) is encoded at every step."""
    calls: list[int] = []
    original = net.encode_many

    def counting(conditions):
        calls.append(len(conditions))
        return original(conditions)

    monkeypatch.setattr(net, "encode_many", counting)
    monkeypatch.setattr(net, "encode", lambda c: pytest.fail("encoded alone"))
    schedule = respace(cosine(), 4)
    with torch.no_grad():
        jobs = [sampling.start(net, schedule, _cond(k), SHAPE, torch.Generator().manual_seed(k))
                for k in range(2)]
        assert calls == [] and all(j.memory is None for j in jobs)  # nothing encoded yet
        while jobs[0].result is None:
            sampling.step(net, jobs)
        assert calls == [2]
        monkeypatch.undo()
        for k, job in enumerate(jobs):
            alone = sampling.sample(net, schedule, _cond(k), SHAPE,
                                    torch.Generator().manual_seed(k)).x0
            torch.testing.assert_close(job.result.x0, alone, atol=1e-5, rtol=1e-5)
        encoded: list[int] = []
        monkeypatch.setattr(net, "encode", lambda c: encoded.append(1) or original([c])[0])
        job = sampling.start(net, schedule, _cond(0), SHAPE, torch.Generator().manual_seed(0),
                             cache_encoder=False)
        while job.result is None:
            sampling.step(net, [job])
        assert len(encoded) == 4 and job.memory is None


def test_batcher_cancel_and_deadline(net):
    import time

    b = Batcher(net, max_rows=8, max_wait_s=0.0)
    try:
        cancel = threading.Event()
        cancel.set()
        with pytest.raises(Cancelled):
            b.runner(cancel)(_window(net, 1000, 0))
        with pytest.raises(DeadlineExceeded):
            b.runner(None, time.monotonic() + 0.05)(_window(net, 1000, 0))
        # The worker still serves after dropping jobs, and runs functions on its thread.
        assert b.runner()(_window(net, 3, 1)).shape == SHAPE
        assert b.call(lambda: threading.current_thread().name) == "torch"
        with pytest.raises(ZeroDivisionError):
            b.call(lambda: 1 / 0)
    finally:
        b.close()



def test_calls_waiting_together_run_as_one_call_each_caller_its_own_result(net):
    """``call_many``: items queued for the same function while the worker is busy run as
    one call (fewer calls than items), each caller gets the result for its own item, and
    when the batched call fails only the caller whose item fails gets the error."""
    b = Batcher(net, max_rows=64, max_wait_s=0.0)
    batches: list[list[int]] = []

    def square_all(items: list[int]) -> list[int]:
        batches.append(list(items))
        if 13 in items:
            raise ValueError("13")
        return [i * i for i in items]

    results: dict[int, object] = {}

    def ask(i: int) -> None:
        try:
            results[i] = b.call_many(square_all, i)
        except ValueError as e:
            results[i] = e

    try:
        for wave in (range(6), range(10, 16)):
            # The worker held in a call of its own until every item of the wave is queued.
            gate = threading.Event()
            held = threading.Thread(target=lambda g=gate: b.call(lambda: g.wait(60)))
            held.start()
            threads = [threading.Thread(target=ask, args=(i,)) for i in wave]
            for t in threads:
                t.start()
            while b._incoming.qsize() < len(threads):
                threading.Event().wait(0.01)
            gate.set()
            for t in threads:
                t.join(60)
            held.join(60)
    finally:
        b.close()
    assert {i: results[i] for i in (*range(6), 10, 11, 12, 14, 15)} == \
        {i: i * i for i in (*range(6), 10, 11, 12, 14, 15)}
    assert isinstance(results[13], ValueError)
    first = [batch for batch in batches if min(batch) < 10]
    assert sorted(x for batch in first for x in batch) == list(range(6))
    assert len(first) == 1  # all six queued together: one call
    # The failing batch was run again item by item: 13 alone failed, the rest succeeded.
    assert [13] in batches and any(len(x) > 1 and 13 in x for x in batches)



def test_windows_measured_together_give_each_the_figures_it_alone_gives():
    """``engine.windows_out`` over the windows of several requests (two objects, one and
    two samples, a shorter last window, one forecast that is not finite) gives each window
    the frames and plausibility it gets alone."""
    import trimesh

    from model.body import CapsuleBody
    from model.data import procedural
    from model.hoi import Motion
    from model.objects import sdf_grid
    from service.engine import windows_out

    body = CapsuleBody()
    box = ObjectAsset.from_mesh(trimesh.creation.box((0.4, 0.3, 0.3)))
    ball = ObjectAsset.from_mesh(trimesh.creation.icosphere(radius=0.15))
    grids = {k: sdf_grid(a, 24) for k, a in (("box", box), ("ball", ball))}
    points = {"box": torch.from_numpy(procedural.box_points((0.4, 0.3, 0.3), 256)).float()[None],
              "ball": torch.from_numpy(ball.vertices[:256]).float()[None]}
    carried = Motion.from_sequences([procedural.carry(frames=FUTURE),
                                     procedural.carry(frames=FUTURE, speed=0.5, heading=1.0)])
    still = Motion.from_sequences([procedural.untouched(frames=FUTURE)])
    broken = Motion(still.joints * float("nan"), still.object_rotation, still.object_translation)
    items = [(carried, points["box"], grids["box"], body),
             (still, points["box"], grids["box"], body),
             (carried.frame_slice(0, 5), points["box"], grids["box"], body),
             (carried, points["ball"], grids["ball"], body),
             (broken, points["box"], grids["box"], body)]
    together = windows_out(items)
    alone = [windows_out([item])[0] for item in items]
    assert together[4] is None and alone[4] is None
    for t, a in zip(together[:4], alone[:4], strict=True):
        assert t is not None and a is not None
        assert t[0] == a[0]  # the frames
        assert len(t[1]) == len(a[1])
        for ts, as_ in zip(t[1], a[1], strict=True):
            assert ts.keys() == as_.keys()
            for key, value in as_.items():
                assert ts[key] == (value if not isinstance(value, float)
                                   else pytest.approx(value, abs=0.011)), key
    assert together[0][1][0]["hand_contact"]  # the carried box is in hand: a real case


def test_registry_single_flight_and_lru(tmp_path, monkeypatch):
    store = DirectoryStore(tmp_path)
    r = Registry(store, points=64, sdf_resolution=12, ttl_s=60, local_capacity=1)
    a = ObjectAsset.from_points(np.random.default_rng(0).normal(size=(50, 3)))
    b = ObjectAsset.from_points(np.random.default_rng(1).normal(size=(50, 3)))
    r.register(PointCloud(a.vertices, ""))
    r.register(PointCloud(b.vertices, ""))  # capacity 1: a is evicted, still in the store
    computed = []
    original = derivation.sdf_grid

    def slow_sdf(asset, resolution):
        computed.append(asset.object_id)
        threading.Event().wait(0.2)
        return original(asset, resolution)

    monkeypatch.setattr(derivation, "sdf_grid", slow_sdf)
    out = []
    threads = [threading.Thread(target=lambda: out.append(r.geometry(a.object_id)))
               for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert computed == [a.object_id]  # six concurrent cold misses, one computation
    assert len({id(g) for g in out}) == 1
    assert out[0].points.points.shape == (64, 3)
    with pytest.raises(UnknownObject):
        r.geometry("obj_unknown")
    assert r.summary(a.object_id)["kind"] == "points"
    # Misses of ids never registered leave nothing behind (no lock per id ever asked for).
    for i in range(200):
        with pytest.raises(UnknownObject):
            r.geometry(f"obj_{i:024x}")
    assert r._flights == {}


@pytest.mark.parametrize("package", sorted(protogen.TARGETS))
def test_generated_grpc_code_is_current(tmp_path, package):
    protogen.generate(tmp_path, package)
    committed = protogen.TARGETS[package] / "interdiff" / "v1"
    for name in ("interdiff_pb2.py", "interdiff_pb2_grpc.py", "interdiff_pb2.pyi"):
        assert filecmp.cmp(tmp_path / "interdiff" / "v1" / name, committed / name,
                           shallow=False), f"{name} is stale: run python -m service.protogen"


def test_cancelling_one_of_several_jobs_leaves_the_others_running(net):
    """Found by the reliability suite: dropping a job that is not first in the active list
    compared jobs field by field (tensors) and killed the worker thread, hanging everyone."""
    b = Batcher(net, max_rows=64, max_wait_s=0.05)
    try:
        cancels = [threading.Event() for _ in range(3)]
        results: dict[int, object] = {}

        def run(k: int) -> None:
            try:
                results[k] = b.runner(cancels[k])(_window(net, 300, k)).shape
            except Cancelled as e:
                results[k] = e

        threads = [threading.Thread(target=run, args=(k,)) for k in range(3)]
        for t in threads:
            t.start()
        threading.Event().wait(0.2)
        cancels[2].set()  # the last-admitted job leaves while the others run
        for t in threads:
            t.join(60)
        assert isinstance(results[2], Cancelled)
        assert results[0] == SHAPE and results[1] == SHAPE
    finally:
        b.close()


def test_unset_steps_are_the_point_forecasts_for_a_deterministic_forecast(tmp_path):
    """A request without steps gets INTERDIFF_POINT_STEPS when its forecast is deterministic
    (DDIM at temperature 0, the one-sample default), INTERDIFF_SAMPLE_STEPS when it samples
    with DDIM and INTERDIFF_DEFAULT_STEPS with DDPM; given steps are kept; point or sample
    steps 0 fall back to the default."""
    from service.engine import Engine, PredictParams, default_steps_of
    from service.settings import Settings

    assert default_steps_of("ddim", 0.0, 25, 2) == 2
    assert default_steps_of("ddim", 1.0, 25, 2) == 25
    assert default_steps_of("ddim", 0.5, 25, 2) == 25
    assert default_steps_of("ddpm", 0.0, 25, 2) == 25
    assert default_steps_of("ddim", 0.0, 25, 0) == 25
    assert default_steps_of("ddim", 1.0, 25, 2, 5) == 5
    assert default_steps_of("ddim", 0.5, 25, 2, 5) == 5
    assert default_steps_of("ddim", 0.0, 25, 2, 5) == 2
    assert default_steps_of("ddpm", 1.0, 25, 2, 5) == 25
    assert default_steps_of("ddpm", 0.0, 25, 2, 5) == 25
    assert default_steps_of("ddim", 0.0, 25, 0, 5) == 25
    past = np.zeros((10, 22, 3)), np.tile([0.0, 0, 0, 1], (10, 1)), np.zeros((10, 3))

    def steps(point_steps: int = 3, sample_steps: int = 4, **kw) -> int:
        engine = Engine(Settings(default_steps=25, point_steps=point_steps,
                                 sample_steps=sample_steps, redis_url=None,
                                 object_dir=tmp_path / "objects"))
        try:
            return engine.validate(PredictParams("box", *past, **kw)).steps
        finally:
            engine.close()

    assert steps() == 3  # one sample: the point forecast
    assert steps(samples=5) == 4  # several: DDIM samples at temperature 1
    assert steps(samples=5, temperature=0.0) == 3  # deterministic, though several
    assert steps(sampler="ddpm") == 25 and steps(samples=5, sampler="ddpm") == 25
    assert steps(steps=7) == 7 and steps(samples=5, steps=7) == 7
    assert steps(point_steps=0) == 25 and steps(samples=5, sample_steps=0) == 25


def test_unset_pace_is_the_point_pace_for_a_deterministic_forecast_only(tmp_path):
    """A request without pace gets INTERDIFF_POINT_PACE when its forecast is deterministic
    (DDIM at temperature 0) and 1 when it samples; a given pace is kept, one out of (0, 1]
    refused."""
    from service.engine import Engine, PredictParams
    from service.errors import InvalidArgument
    from service.settings import Settings

    past = np.zeros((10, 22, 3)), np.tile([0.0, 0, 0, 1], (10, 1)), np.zeros((10, 3))
    engine = Engine(Settings(point_pace=0.6, redis_url=None, object_dir=tmp_path / "objects"))
    try:
        def pace(**kw) -> float:
            return engine.validate(PredictParams("box", *past, **kw)).pace

        assert pace() == 0.6  # one sample: the point forecast
        assert pace(samples=5) == 1.0 and pace(sampler="ddpm") == 1.0  # sampled
        assert pace(samples=5, temperature=0.0) == 0.6  # deterministic, though several
        assert pace(pace=1.0) == 1.0 and pace(samples=5, pace=0.3) == 0.3
        for bad in (0.0, 1.2, float("nan")):
            with pytest.raises(InvalidArgument):
                pace(pace=bad)
    finally:
        engine.close()


def test_unset_blend_is_the_point_blend_for_a_deterministic_forecast_only(tmp_path):
    """A request without blend gets INTERDIFF_POINT_BLEND when its forecast is deterministic
    and the direct forecaster is loaded (``long``: a horizon past its 100 frames), and no
    blend when it samples; a given blend is kept, true refused without the forecaster."""
    from model.nets.denoiser import CONFIGS, InteractionDenoiser
    from model.nets.horizon import HorizonRegressor
    from model.predictor import Normalizer, Predictor
    from service.engine import Engine, PredictParams
    from service.errors import InvalidArgument
    from service.settings import Settings

    past = np.zeros((10, 22, 3)), np.tile([0.0, 0, 0, 1], (10, 1)), np.zeros((10, 3))
    engine = Engine(Settings(point_blend="always", redis_url=None,
                             object_dir=tmp_path / "objects"))
    try:
        def blend(**kw) -> bool:
            return engine.validate(PredictParams("box", *past, **kw)).blend

        assert blend() is False  # nothing loaded: no forecaster to blend toward
        with pytest.raises(InvalidArgument, match="no direct forecaster"):
            blend(blend=True)
        net = InteractionDenoiser(CONFIGS["tiny"])
        d = net.config.features
        engine.predictor = Predictor(net, Normalizer(torch.zeros(d), torch.ones(d)),
                                     direct=HorizonRegressor())
        assert blend() is True  # one sample: the point forecast
        assert blend(samples=5) is False and blend(sampler="ddpm") is False  # sampled
        assert blend(samples=5, temperature=0.0) is True  # deterministic, though several
        assert blend(blend=False) is False and blend(samples=5, blend=True) is True
        with pytest.raises(InvalidArgument, match="true or false"):
            blend(blend="yes")
        for policy, short, long in (("long", False, True), ("never", False, False)):
            engine.settings = Settings(point_blend=policy, redis_url=None,
                                       object_dir=tmp_path / "objects")
            assert blend(horizon=100) is short and blend(horizon=101) is long
            assert blend(horizon=101, samples=5) is False
    finally:
        engine.close()


def test_unset_sampler_follows_the_servers_policy():
    """auto: DDIM, one sample at temperature 0 (the point forecast), several at temperature
    1; a named policy or a request's own choice is kept."""
    from service.engine import resolve_sampler

    assert resolve_sampler(None, None, 1, "auto") == ("ddim", 0.0)
    assert resolve_sampler(None, None, 5, "auto") == ("ddim", 1.0)
    assert resolve_sampler(None, 0.5, 1, "auto") == ("ddim", 0.5)
    assert resolve_sampler("ddpm", None, 1, "auto") == ("ddpm", 1.0)
    assert resolve_sampler(None, None, 1, "ddpm") == ("ddpm", 1.0)
    assert resolve_sampler(None, None, 3, "ddim") == ("ddim", 1.0)
    assert resolve_sampler("ddim", 0.0, 4, "ddpm") == ("ddim", 0.0)
