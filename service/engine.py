"""The prediction engine: the one model instance, request validation, admission, rollout.

Transport-neutral: the HTTP app and the gRPC servicer turn their requests into
``PredictParams`` and the engine's exceptions into status codes.
"""

from __future__ import annotations

import dataclasses
import logging
import secrets
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from model import body_kernels
from model.body import MARKER_NAMES, CapsuleBody
from model.consensus import medoid
from model.correction import CONTACT, CorrectionMode, Corrector
from model.data import procedural
from model.diffusion.sampling import SAMPLERS
from model.geometry import HAND_REACH, plausibility
from model.guidance import Both, GuidanceConfig, GuidanceMode
from model.hoi import FUTURE, NUM_JOINTS, PAST, Motion
from model.objects import SDFGrid
from model.predictor import Predictor
from model.rotations import matrix_to_quat, quat_to_matrix
from model.timing import section
from service import metrics, request_ids, tracing
from service.batcher import Batcher
from service.derivation import MeshFile, PointCloud, Source, Workers
from service.errors import InvalidArgument, NotReady, OutOfRange, QueueFull, TooLarge
from service.registry import DirectoryStore, RedisStore, Registry
from service.settings import CORRECTIONS, Settings, redacted
from service.workers import Peers

log = logging.getLogger(__name__)


MAX_COORDINATE_M = 1000.0  # every number of a past: positions in metres, quaternions
DIAGNOSTIC_POINTS = 256  # object points (a fixed subset) for the penetration diagnostics


@dataclass(frozen=True)
class PredictParams:
    """A prediction request as a transport delivered it: unchecked, optional fields None."""

    object_id: str
    joints: npt.ArrayLike  # (H, 22, 3)
    object_rotation: npt.ArrayLike  # (H, 4) x y z w
    object_translation: npt.ArrayLike  # (H, 3)
    horizon: int | None = None
    samples: int | None = None
    steps: int | None = None
    correction: bool | str | None = None  # a bool, or one of CORRECTIONS
    seed: int | None = None
    sampler: str | None = None
    temperature: float | None = None
    hold: float | None = None  # m; 0: off
    pace: float | None = None  # (0, 1]; 1: the windows as forecast
    blend: bool | None = None  # drawn toward the direct forecast (Predictor.rollout)


def resolve_sampler(sampler: str | None, temperature: float | None, samples: int,
                    policy: str) -> tuple[str, float]:
    """A request's sampler and temperature, unset ones filled by the server's policy
    (``INTERDIFF_DEFAULT_SAMPLER``). ``auto``: DDIM; one sample is the point forecast, at
    temperature 0 (the same answer for every seed, and the most accurate single forecast by
    cross-validation); several are at temperature 1 (each from its own initial noise: by
    cross-validation they cover the real future better than DDPM's, best of 5 in every fold).
    ``ddpm`` / ``ddim``: that sampler at temperature 1. A given sampler or temperature is kept
    as it is."""
    point = sampler is None and policy == "auto" and samples == 1
    if sampler is None:
        sampler = "ddim" if policy == "auto" else policy
    if temperature is None:
        return sampler, 0.0 if point else 1.0
    return sampler, float(temperature)


def deterministic(sampler: str, temperature: float) -> bool:
    """Whether a forecast is the same for every seed: DDIM at temperature 0 (the
    one-sample point forecast of the ``auto`` policy)."""
    return sampler == "ddim" and temperature == 0.0


def default_pace_of(sampler: str, temperature: float, point: float) -> float:
    """The pace of a request that gives none: ``point`` (``INTERDIFF_POINT_PACE``) for a
    deterministic forecast, whose later windows hedge towards stillness; 1 for sampling,
    whose samples should each move as the model forecasts."""
    return point if deterministic(sampler, temperature) else 1.0


def default_steps_of(sampler: str, temperature: float, default: int, point: int,
                     sampled: int = 0) -> int:
    """The steps of a request that gives none: ``point`` (``INTERDIFF_POINT_STEPS``) for a
    deterministic forecast (DDIM at temperature 0: the one-sample point forecast of the
    ``auto`` policy), whose x0 estimate from the first, noisiest step is already the mean
    forecast and whose later steps only sharpen it (by cross-validation 2 steps are as close
    as 25 or closer, docs/generalisation.md); ``sampled`` (``INTERDIFF_SAMPLE_STEPS``) for
    DDIM samples at a temperature above 0 (the ``auto`` policy's several samples: by four
    folds 3 steps are as close as 5 and 25, best of 5 and consensus alike); ``default``
    (``INTERDIFF_DEFAULT_STEPS``) for DDPM, whose ancestral steps were never tried that few.
    ``point`` or ``sampled`` 0: ``default`` in their place."""
    if deterministic(sampler, temperature):
        return point or default
    return sampled if sampled and sampler == "ddim" else default


def default_steps(s: Settings, sampler: str, temperature: float) -> int:
    """``default_steps_of`` under these settings (the steps a request that gives none gets)."""
    return default_steps_of(sampler, temperature, s.default_steps, s.point_steps,
                            s.sample_steps)


@dataclass(frozen=True)
class ValidRequest:
    """A checked request: the last past frames the model reads (H, or up to
    ``Engine.context_frames`` for a model with a longer past), every default filled in."""

    object_id: str
    joints: np.ndarray  # (H', 22, 3)
    object_rotation: np.ndarray  # (H', 4), unit quaternions
    object_translation: np.ndarray  # (H', 3)
    horizon: int
    samples: int
    steps: int
    correction: str  # one of CORRECTIONS
    seed: int
    sampler: str = "ddpm"
    temperature: float = 1.0
    hold: float = 0.0  # m (model.geometry.hold_until_touched; 0: off)
    pace: float = 1.0  # the later windows' speed (model.predictor.Predictor.rollout; 1: off)
    blend: bool = False  # the first frames drawn toward the direct forecast (the same)


@dataclass
class WindowOut:
    index: int
    first_frame: int
    frames: list[list[dict]]  # [sample][frame] -> {joints, object_rotation, object_translation}
    diagnostics: dict


@dataclass
class RolloutSummary:
    """The last message of a forecast. ``consensus_sample``: the index of the medoid sample
    (closest on average to the others over the whole forecast)."""

    object_id: str
    horizon: int
    samples: int
    steps: int
    correction: bool
    seed: int
    windows: int = 0
    compute_seconds: float = 0.0
    model: str = "interdiff"
    consensus_sample: int = 0
    sampler: str = "ddpm"
    temperature: float = 1.0
    correction_mode: str = "none"  # one of CORRECTIONS
    hold: float = 0.0  # m: the object held still until a forecast wrist came this near
    pace: float = 1.0  # each window after the first played at this fraction of its speed
    blend: bool = False  # the first frames drawn toward the direct forecaster's forecast

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _array(name: str, value, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InvalidArgument(name, f"not a numeric array ({e})") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape,
                                                                           strict=True)):
        want = " x ".join("H" if s is None else str(s) for s in shape)
        raise InvalidArgument(name, f"expected shape {want}, got {' x '.join(map(str, a.shape))}")
    if not np.isfinite(a).all():
        raise InvalidArgument(name, "contains NaN or infinite values")
    if np.abs(a).max(initial=0.0) > MAX_COORDINATE_M:
        raise InvalidArgument(name, f"values beyond +-{MAX_COORDINATE_M:g} (metres, or "
                              "quaternion components), outside the model's range")
    return a


class Engine:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.guidance = GuidanceConfig.parse(settings.guidance)
        if settings.redis_url:
            self.store: RedisStore | DirectoryStore = RedisStore(settings.redis_url,
                                                                 settings.redis_timeout_s)
        else:
            self.store = DirectoryStore(settings.object_dir)
        log.info("object store: %s", self.store.name if settings.redis_url is None
                 else f"redis ({redacted(settings.redis_url)})")
        workers = Workers(settings.derive_timeout_s, settings.derive_memory_mb * 2**20,
                          settings.derive_workers)
        self.registry = Registry(self.store, points=settings.surface_points,
                                 sdf_resolution=settings.sdf_resolution,
                                 ttl_s=settings.derived_ttl_s,
                                 local_capacity=settings.local_cache_objects, deriver=workers)
        self.registry.keep(settings.store_check_s)
        self.predictor: Predictor | None = None
        self.corrector: Corrector | None = None
        self.body = CapsuleBody()  # the body of the diagnostics (the corrector's, the default)
        self.batcher: Batcher | None = None
        self.ready = threading.Event()
        self.draining = threading.Event()
        self._admitted = 0
        self._admit_lock = threading.Lock()
        self.load_error: str | None = None
        # One of several workers: every worker's readiness (service/workers.py).
        self.peers = (Peers(settings.worker_dir, settings.workers, settings.worker)
                      if settings.worker is not None and settings.worker_dir is not None
                      else None)

    def serving(self) -> bool:
        """Whether readiness is true: warm and not draining, and, for one of several workers,
        every worker warm (``service/workers.py``)."""
        return (self.ready.is_set() and not self.draining.is_set()
                and (self.peers is None or self.peers.all_ready()))

    # Life cycle.

    def load_and_warm(self) -> None:
        """Load and warm up in the calling thread, the batcher on a thread of its own (for
        in-process use; the service runs the batcher on its main thread: ``load``, then
        ``warm`` from another thread while the main thread runs ``batcher.serve``)."""
        if self.load():
            self.warm()

    def load(self, *, batcher_thread: bool = True) -> bool:
        """Load the checkpoints once and build the batcher; False (and ``load_error``) if
        they cannot be loaded."""
        try:
            s = self.settings
            if s.torch_threads:
                torch.set_num_threads(s.torch_threads)
            body_kernels.enable(s.geometry_kernels)
            if s.geometry_kernels:  # compiled (or read from numba's cache) before any request
                log.info("geometry loops compiled in %.1f s", body_kernels.warm())
            t0 = time.perf_counter()
            direct = s.horizon_checkpoint if s.horizon_checkpoint is not None and \
                s.horizon_checkpoint.exists() else None
            self.predictor = Predictor.load(s.diffusion_checkpoint, traced=s.torchscript,
                                            direct=direct)
            if direct is None and self.predictor.network.config.plan:
                raise FileNotFoundError(
                    f"the diffusion model reads a plan, which needs the direct forecaster: "
                    f"none at {s.horizon_checkpoint} (INTERDIFF_HORIZON_CHECKPOINT)")
            if direct is None:
                log.warning("no direct forecaster at %s: blending is off", s.horizon_checkpoint)
            else:
                log.info("direct forecaster %s loaded", direct)
            if s.corrector_checkpoint is not None and s.corrector_checkpoint.exists():
                self.corrector = Corrector.load(s.corrector_checkpoint, traced=s.torchscript)
                log.info("corrector %s loaded", s.corrector_checkpoint)
            else:
                log.warning("no corrector at %s: correction is off", s.corrector_checkpoint)
            self.batcher = Batcher(self.predictor.net, s.max_batch, s.max_wait_ms / 1000,
                                   thread=batcher_thread)
            log.info("model %s loaded in %.1f s", s.diffusion_checkpoint,
                     time.perf_counter() - t0)
            return True
        except Exception as e:
            self.load_error = f"{type(e).__name__}: {e}"
            log.exception("model failed to load")
            return False

    def warm(self, before_ready: Callable[[], object] | None = None) -> None:
        """One real prediction through the batcher, ``before_ready()`` if given, then report
        ready (the batcher must be serving)."""
        try:
            t0 = time.perf_counter()
            self._warm()
            log.info("warm in %.1f s", time.perf_counter() - t0)
            if before_ready is not None:
                before_ready()
            self.ready.set()
        except Exception as e:
            self.load_error = f"{type(e).__name__}: {e}"
            log.exception("the warm-up prediction failed")

    def _warm(self) -> None:
        """One default request on a carried box, its geometry derived by the worker (which
        starts the fork server), so the first caller meets warm code paths."""
        assert self.predictor is not None and self.batcher is not None
        s = self.settings
        box = PointCloud(procedural.box_points((0.3, 0.33, 0.3)), "warm-up box")
        derived = self.registry.deriver.run(box, s.surface_points, s.sdf_resolution)
        past, pts = self.batcher.call(lambda: (
            Motion.from_sequences([procedural.carry(frames=PAST)]),
            torch.from_numpy(derived.points.points)[None]))
        mode = self._mode(self._correction(None), derived.sdf)
        sampler, temperature = resolve_sampler(None, None, s.default_samples,
                                               s.default_sampler)
        list(self.predictor.rollout(
            past, pts, s.default_horizon, samples=s.default_samples, run=self.batcher.runner(),
            steps=default_steps(s, sampler, temperature),
            correction=mode, ddim=sampler == "ddim", temperature=temperature,
            hold=s.default_hold, pace=default_pace_of(sampler, temperature, s.point_pace),
            blend=self._blend(None, sampler, temperature, s.default_horizon),
            seam_from=s.seam_from))

    def close(self) -> None:
        if self.batcher is not None:
            self.batcher.close()
        self.registry.close()

    @property
    def in_flight(self) -> int:
        return self._admitted

    def metadata(self) -> dict:
        meta = self.predictor.meta if self.predictor else {}
        return {
            "name": "interdiff", "ready": self.ready.is_set(), "load_error": self.load_error,
            "object_store": self.store.name,
            "checkpoint": str(self.settings.diffusion_checkpoint),
            "diffusion": {"config": meta.get("config"), "config_name": meta.get("config_name"),
                          "step": meta.get("step"), "git_commit": meta.get("git_commit"),
                          "seed": meta.get("seed"), "val_figures": meta.get("val_figures"),
                          "data": meta.get("data"), "split": meta.get("split"),
                          "target": self.predictor.target.kind if self.predictor else None,
                          "train_config": meta.get("train_config"),
                          "train_command": meta.get("train_command"),
                          "crossval": meta.get("crossval")},
            "direct": self._direct_metadata(),
            "corrector": None if self.corrector is None else {
                "checkpoint": str(self.settings.corrector_checkpoint),
                "config": self.corrector.meta.get("config"),
                "step": self.corrector.meta.get("step"),
                "git_commit": self.corrector.meta.get("git_commit"),
                "val_figures": self.corrector.meta.get("val_figures")},
            "limits": {"max_horizon": self.settings.max_horizon,
                       "max_samples": self.settings.max_samples,
                       "max_steps": self.settings.max_steps, "past_frames": PAST,
                       "context_frames": self.context_frames(),
                       "window_frames": FUTURE},
            "defaults": {"horizon": self.settings.default_horizon,
                         "samples": self.settings.default_samples,
                         "steps": self.settings.default_steps,
                         "point_steps": self.settings.point_steps,
                         "sample_steps": self.settings.sample_steps,
                         "point_pace": self.settings.point_pace,
                         "point_blend": self.settings.point_blend,
                         "seam_from": self.settings.seam_from},
        }

    def _direct_metadata(self) -> dict | None:
        """The direct forecaster's record (``python -m model train horizon``), if loaded."""
        direct = self.predictor.direct if self.predictor else None
        if direct is None:
            return None
        m = direct.meta
        return {"checkpoint": str(self.settings.horizon_checkpoint),
                "config": dataclasses.asdict(direct.config), "git_commit": m.get("git_commit"),
                "seed": m.get("seed"), "train_config": m.get("train_config"),
                "train_command": m.get("train_command"), "split": m.get("split"),
                "data": m.get("data"), "figures": m.get("figures")}

    # Objects.

    def register(self, source: Source) -> dict:
        """Register a mesh file or point cloud (the one place their limits are checked, for
        both transports); raises TooLarge, InvalidArgument, ObjectError, QueueFull or
        StoreUnavailable. The same content gives the same id."""
        s = self.settings
        if isinstance(source, MeshFile) and len(source.data) > s.max_mesh_bytes:
            raise TooLarge(source.field, f"{len(source.data)} bytes, the limit is "
                           f"{s.max_mesh_bytes}")
        if isinstance(source, PointCloud) and not 4 <= len(source.points) <= s.max_points:
            raise InvalidArgument(source.field, f"{len(source.points)} points, expected 4 to "
                                  f"{s.max_points}")
        return self.registry.register(source)

    def object_summary(self, object_id: str) -> dict:
        return self.registry.summary(object_id)

    def object_shape(self, object_id: str) -> dict:
        """The registered mesh (vertices, faces) or point cloud (faces None), in the object's
        own frame: what a viewer draws."""
        asset = self.registry.stored_asset(object_id)
        return {"object_id": asset.object_id, "kind": asset.kind,
                "vertices": asset.vertices.tolist(),
                "faces": None if asset.faces is None else asset.faces.tolist()}

    # Prediction.

    def validate(self, p: PredictParams) -> ValidRequest:
        s = self.settings
        joints = _array("past.joints", p.joints, (None, NUM_JOINTS, 3))
        h = joints.shape[0]
        rot = _array("past.object_rotation", p.object_rotation, (h, 4))
        trans = _array("past.object_translation", p.object_translation, (h, 3))
        if h < PAST:
            raise InvalidArgument("past", f"need at least {PAST} frames, got {h}")
        if h > s.max_past_frames:
            raise InvalidArgument("past", f"at most {s.max_past_frames} frames, got {h}")
        norms = np.linalg.norm(rot, axis=-1)
        if (norms < 1e-6).any():
            raise InvalidArgument("past.object_rotation", "zero quaternion")

        def bounded(name: str, value: int | None, default: int, top: int) -> int:
            v = default if value is None or value == 0 else int(value)
            if not 1 <= v <= top:
                raise InvalidArgument(name, f"must be between 1 and {top}, got {v}")
            return v

        horizon = bounded("horizon", p.horizon, s.default_horizon, s.max_horizon)
        samples = bounded("samples", p.samples, s.default_samples, s.max_samples)
        correction = self._correction(p.correction)
        if not isinstance(p.object_id, str) or not p.object_id:
            raise InvalidArgument("object_id", "required")
        seed = secrets.randbits(63) if p.seed is None else int(p.seed)
        if not 0 <= seed < 2**63:
            raise InvalidArgument("seed", "must be in [0, 2^63)")
        if p.sampler and p.sampler not in SAMPLERS:
            raise InvalidArgument("sampler", f"one of {', '.join(SAMPLERS)}, got {p.sampler!r}")
        sampler, temperature = resolve_sampler(p.sampler or None, p.temperature, samples,
                                               s.default_sampler)
        if not 0.0 <= temperature <= 1.0:  # NaN fails too
            raise InvalidArgument("temperature", f"must be between 0 and 1, got {temperature}")
        steps = bounded("steps", p.steps, default_steps(s, sampler, temperature),
                        min(s.max_steps, 1000))
        hold = s.default_hold if p.hold is None else float(p.hold)
        if not 0.0 <= hold <= HAND_REACH:  # NaN fails too
            raise InvalidArgument("hold", f"must be between 0 and {HAND_REACH:g} m, got {hold}")
        pace = (default_pace_of(sampler, temperature, s.point_pace) if p.pace is None
                else float(p.pace))
        if not 0.0 < pace <= 1.0:  # NaN fails too
            raise InvalidArgument("pace", f"must be in (0, 1], got {pace}")
        blend = self._blend(p.blend, sampler, temperature, horizon)
        n = self.context_frames()  # the last H frames, and a longer past's before them
        return ValidRequest(p.object_id, joints[-n:], rot[-n:] / norms[-n:, None],
                             trans[-n:], horizon, samples, steps, correction, seed, sampler,
                             temperature, hold, pace, blend)

    def _blend(self, value: bool | None, sampler: str, temperature: float, horizon: int
               ) -> bool:
        """A request's blend: as given (true needs the direct forecaster), or unset, when the
        forecaster is loaded and the forecast is deterministic, the server's ``point_blend``
        (``long``: a horizon past the forecaster's frames), and off for sampled ones (their
        samples would all be drawn toward one forecast)."""
        direct = self.predictor.direct if self.predictor is not None else None
        if value is None:
            if direct is None or not deterministic(sampler, temperature):
                return False
            policy = self.settings.point_blend
            return policy == "always" or (policy == "long" and horizon > direct.config.frames)
        if not isinstance(value, bool):
            raise InvalidArgument("blend", f"true or false, got {value!r}")
        if value and direct is None:
            raise InvalidArgument("blend", "no direct forecaster is loaded")
        return value

    def context_frames(self) -> int:
        """The past frames the served model reads: H, or more for a model with a history
        (``DenoiserConfig.history``)."""
        return self.predictor.context_frames if self.predictor else PAST

    def _correction(self, value: bool | str | None) -> str:
        """A request's correction as one of CORRECTIONS (unset: the server's default)."""
        if value is None:
            value = self.settings.default_correction
            if self.corrector is None:  # the default falls back to what needs no corrector
                value = {"both": "guidance", "corrector": "none"}.get(value, value)
            return value
        if isinstance(value, bool):
            value = "corrector" if value else "none"
        if value not in CORRECTIONS:
            raise InvalidArgument("correction", f"true, false or one of "
                                  f"{', '.join(CORRECTIONS)}, got {value!r}")
        if value in ("corrector", "both") and self.corrector is None:
            raise InvalidArgument("correction", "no interaction corrector is loaded")
        return value

    def _mode(self, correction: str, sdf: SDFGrid) -> CorrectionMode | GuidanceMode | Both | None:
        corrector = (CorrectionMode(self.corrector, max_t=self.settings.corrector_max_t)
                     if self.corrector else None)
        if correction == "corrector":
            return corrector
        if correction == "guidance":
            return GuidanceMode(sdf, self.guidance)
        if correction == "both":
            assert corrector is not None
            return Both(corrector, GuidanceMode(sdf, self.guidance))
        return None

    def _admit(self) -> None:
        if self.draining.is_set():
            raise NotReady("draining: the service is shutting down")
        if not self.ready.is_set():
            raise NotReady("the model is not loaded yet" if self.load_error is None
                           else f"the model failed to load: {self.load_error}")
        with self._admit_lock:
            if self._admitted >= self.settings.queue_size:
                raise QueueFull(f"{self._admitted} requests in flight, the limit is "
                                f"{self.settings.queue_size}; retry later")
            self._admitted += 1
            metrics.IN_FLIGHT.set(self._admitted)

    def _release(self) -> None:
        with self._admit_lock:
            self._admitted -= 1
            metrics.IN_FLIGHT.set(self._admitted)

    def rollout(self, params: PredictParams, cancel: threading.Event | None = None,
                deadline: float | None = None) -> Iterator[WindowOut | RolloutSummary]:
        """Validate, admit, and yield each window, then the summary. Raises before the first
        window for bad input (InvalidArgument), unknown objects (UnknownObject), a full queue
        (QueueFull), not ready (NotReady) or a store outage (StoreUnavailable)."""
        p = self.validate(params)
        self._admit()
        span = None
        try:
            geo = self.registry.geometry(p.object_id)
            predictor, batcher = self.predictor, self.batcher
            assert predictor is not None and batcher is not None
            # Every tensor operation runs on the batcher's torch thread (see service/batcher).
            past, pts = batcher.call(lambda: _past_of(p, geo.points.points))
            diag_points = pts[:, :DIAGNOSTIC_POINTS]
            summary = RolloutSummary(p.object_id, p.horizon, p.samples, p.steps,
                                     p.correction != "none", p.seed, sampler=p.sampler,
                                     temperature=p.temperature, correction_mode=p.correction,
                                     hold=p.hold, pace=p.pace, blend=p.blend)
            mode = self._mode(p.correction, geo.sdf)
            t0 = time.perf_counter()
            parts: list[Motion] = []
            span = tracing.start_forecast({
                "object_id": p.object_id, "horizon": p.horizon, "samples": p.samples,
                "steps": p.steps, "correction": p.correction,
                "request_id": request_ids.CURRENT.get()})
            run = batcher.runner(cancel, deadline, tracing.context_of(span))
            for w in predictor.rollout(past, pts, p.horizon, samples=p.samples, steps=p.steps,
                                       seed=p.seed, run=run,
                                       correction=mode, ddim=p.sampler == "ddim",
                                       temperature=p.temperature, hold=p.hold,
                                       pace=p.pace, blend=p.blend,
                                       seam_from=self.settings.seam_from):
                out = batcher.call_many(windows_out, (w.future, diag_points, geo.sdf,
                                                      self.body))
                if out is None:
                    raise OutOfRange("past", "the forecast is not finite: the past lies "
                                     "outside the range the model was trained on")
                frames, checks = out
                summary.windows += 1
                parts.append(w.future)
                yield WindowOut(w.index, w.first_frame, frames,
                                {"index": w.index, "first_frame": w.first_frame,
                                 "frames": w.future.frames, "corrected_steps": w.corrections,
                                 "reference": w.reference, "compute_seconds": w.seconds,
                                 "plausibility": checks})
            summary.consensus_sample = batcher.call(lambda: medoid(Motion.concat(parts, 1)))
            summary.compute_seconds = time.perf_counter() - t0
            if span is not None:
                span.set_attribute("windows", summary.windows)
            yield summary
        finally:
            if span is not None:
                span.end()
            self._release()


def _past_of(p: ValidRequest, points: np.ndarray) -> tuple[Motion, torch.Tensor]:
    """A checked request's past (1, H') and its object's points (1, P, 3) as tensors."""
    as_t = lambda a: torch.tensor(a, dtype=torch.float32)[None]  # noqa: E731
    return (Motion(as_t(p.joints), quat_to_matrix(as_t(p.object_rotation)),
                   as_t(p.object_translation)), torch.from_numpy(points)[None])


WindowItem = tuple[Motion, torch.Tensor, SDFGrid, CapsuleBody]  # (S, F), (1, P, 3), grid, body


def windows_out(items: list[WindowItem]) -> list[tuple[list[list[dict]], list[dict]] | None]:
    """Finished windows' frames as lists and their plausibility per sample, each None if
    its forecast is not finite. The windows of one object and length (the same grid, points,
    body and frames) are measured as one batch (``Batcher.call_many`` brings the
    windows of concurrent requests together): each window's figures are the ones it alone
    gives, to rounding."""
    out: list[tuple[list[list[dict]], list[dict]] | None] = [None] * len(items)
    groups: dict[tuple, list[int]] = {}
    for k, (m, points, sdf, body) in enumerate(items):
        if _finite(m):
            key = (id(sdf), points.data_ptr(), points.shape, id(body), m.frames)
            groups.setdefault(key, []).append(k)
    for ks in groups.values():
        _, points, sdf, body = items[ks[0]]
        with section("frames to lists"):
            frames = [frames_of(items[k][0]) for k in ks]
        with section("plausibility"):
            checks = plausibility_of(Motion.concat([items[k][0] for k in ks], 0), points,
                                     sdf, body)
        start = 0
        for k, f in zip(ks, frames, strict=True):
            out[k] = f, checks[start:start + len(f)]
            start += len(f)
    return out


def plausibility_of(m: Motion, points: torch.Tensor, sdf: SDFGrid, body: CapsuleBody
                    ) -> list[dict]:
    """(S, F) samples in the caller's world (floor z = 0) -> per sample: penetration both
    ways, the ground, the hand's contact and foot skating (``model.geometry.plausibility``)."""
    p = plausibility(body, m, points.expand(m.joints.shape[0], -1, -1), sdf, CONTACT)
    mm = lambda x: [round(float(v) * 1000, 2) for v in x]  # noqa: E731
    pct = lambda x: [round(float(v) * 100, 2) for v in x]  # noqa: E731
    return [{"body_into_object_mm": a, "hand_inside_object_pct": b,
             "object_into_body_mm": c, "object_inside_body_pct": d, "ground_penetration_mm": e,
             "hand_contact": k >= 0, "contact_marker": MARKER_NAMES[k] if k >= 0 else None,
             "foot_skating_pct": f}
            for a, b, c, d, e, k, f in zip(mm(p.body_depth), pct(p.hand_inside),
                                           mm(p.object_depth), pct(p.object_inside),
                                           mm(p.ground), p.contact_marker.tolist(),
                                           pct(p.foot_skating), strict=True)]


def _finite(m: Motion) -> bool:
    return bool(torch.isfinite(m.joints).all() and torch.isfinite(m.object_rotation).all()
                and torch.isfinite(m.object_translation).all())


def frames_of(m: Motion) -> list[list[dict]]:
    """(S, F) motion -> [sample][frame] -> {joints, object_rotation, object_translation}."""
    q = matrix_to_quat(m.object_rotation).tolist()
    j, t = m.joints.tolist(), m.object_translation.tolist()
    return [[{"joints": j[s][f], "object_rotation": q[s][f], "object_translation": t[s][f]}
             for f in range(m.frames)] for s in range(len(j))]


__all__ = ["Engine", "PredictParams", "WindowOut", "RolloutSummary"]
