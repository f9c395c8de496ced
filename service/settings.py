"""All settings, from environment variables with the ``INTERDIFF_`` prefix."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ROOT = Path(__file__).resolve().parents[1]


def redacted(url: str) -> str:
    """A URL fit for logs: its password, if any, replaced by ***."""
    from urllib.parse import urlsplit, urlunsplit

    parts = urlsplit(url)
    if parts.password is None:
        return url
    user = parts.username or ""
    host = parts.hostname or ""
    netloc = f"{user}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


# What corrects each x0 estimate: nothing, the interaction corrector, physics guidance
# (model/guidance.py), or the corrector then guidance.
CorrectionName = Literal["none", "corrector", "guidance", "both"]
SamplerPolicy = Literal["auto", "ddpm", "ddim"]
BlendPolicy = Literal["never", "long", "always"]
CORRECTIONS: tuple[str, ...] = get_args(CorrectionName)
# The words that still mean a boolean ``correction``: true is the corrector, false is none.
TRUE_WORDS, FALSE_WORDS = ("true", "1", "yes"), ("false", "0", "no")


class Settings(BaseSettings):
    """Service settings. Each field is read from ``INTERDIFF_<FIELD NAME IN CAPITALS>``."""

    model_config = SettingsConfigDict(env_prefix="INTERDIFF_", extra="ignore")

    host: str = Field("0.0.0.0", description="address both servers bind")
    http_port: int = Field(8000, description="HTTP port")
    grpc_port: int = Field(50051, description="gRPC port")
    diffusion_checkpoint: Path = Field(ROOT / "checkpoints" / "diffusion.pt",
                                       description="the diffusion model's weights")
    corrector_checkpoint: Path | None = Field(
        ROOT / "checkpoints" / "corrector.pt",
        description="the interaction corrector's weights; a missing file turns correction off")
    horizon_checkpoint: Path | None = Field(
        ROOT / "checkpoints" / "horizon.pt",
        description="the direct long-horizon forecaster's weights that blended forecasts draw "
        "toward (python -m model train horizon); a missing file turns blending off")
    redis_url: str | None = Field(None, description="Redis for objects and derived geometry; "
                                  "unset: a local directory store")
    object_dir: Path = Field(Path("var/objects"), description="the local store's directory")
    redis_timeout_s: float = Field(0.5, description="Redis connect and command timeout")
    derived_ttl_s: int = Field(7 * 24 * 3600, description="TTL of cached point clouds and SDFs")
    local_cache_objects: int = Field(64, description="objects kept in the in-process cache")
    surface_points: int = Field(2048, description="surface points derived per object")
    sdf_resolution: int = Field(64, description="SDF grid resolution per axis")
    default_steps: int = Field(25, description="reverse diffusion steps when not given and "
                               "neither point_steps nor sample_steps applies (DDPM; 25: "
                               "chosen by the folds, docs/generalisation.md)")
    sample_steps: int = Field(3, ge=0, description="reverse diffusion steps of DDIM samples at "
                              "a temperature above 0 (by default several samples) when not "
                              "given; 0: default_steps (3: as close as 5 and 25 by four folds, "
                              "for 3 / 25 of the denoiser calls, docs/generalisation.md)")
    point_steps: int = Field(1, ge=0, description="reverse diffusion steps of a deterministic "
                             "forecast (DDIM at temperature 0: by default the one-sample point "
                             "forecast) when not given; 0: default_steps (1: the network's x0 "
                             "estimate from the noisiest step, then guided; chosen by the "
                             "folds, docs/generalisation.md)")
    point_pace: float = Field(1.0, gt=0.0, le=1.0, description="a deterministic forecast "
                              "(DDIM at temperature 0) whose request does not say plays each "
                              "window after the first at this fraction of the speed it was "
                              "forecast at (model.predictor.Predictor.rollout); a sampled one "
                              "at 1; 1: off (1: by four folds 0.6 is no closer at 100 frames, "
                              "only slower and less in the object; docs/generalisation.md)")
    point_blend: BlendPolicy = Field(
        "always", description="which deterministic forecasts (DDIM at temperature 0) whose "
        "request does not say are blended toward the direct forecaster's (its first 100 "
        "frames, frame t by t / 100; model.predictor.Predictor.rollout): never, long (those "
        "longer than its 100 frames) or always; sampled ones never (always, since session 29: "
        "by four folds the blend, with guidance's push once more on its later windows and the "
        "hold on the direct forecast, is closer on the body at 25 and 100 frames, 0.676x the "
        "better of zero and constant velocity against 0.713x, and on the object, and leaves "
        "0.86 % of the object in the body at 100 frames against 0.88, under issue 11's bar "
        "0.90; past frame 100 the plain rollout's window joins jump and the blended ones do "
        "not; docs/generalisation.md)")
    seam_from: int = Field(100, ge=0, description="every window of a forecast that starts at "
                           "or after this frame is made to start where the motion was going "
                           "(its first frame's offset from the constant-velocity step, fading "
                           "over the window; model.predictor.seamed), sampled or not; a value "
                           "of max_horizon or more: never (100: past frame 100 the rollout's "
                           "joins jump, and every figure measured up to 100 frames holds; "
                           "docs/generalisation.md)")
    max_steps: int = Field(1000, description="most steps a request may ask for")
    default_horizon: int = Field(25, description="future frames when not given")
    max_horizon: int = Field(300, description="most future frames a request may ask for")
    default_samples: int = Field(1, description="samples when not given")
    max_samples: int = Field(10, description="most samples a request may ask for")
    default_correction: CorrectionName = Field(
        "guidance", description="what corrects a forecast whose request does not say: none, "
        "corrector, guidance or both (guidance: the cross-validated choice, docs/physics.md: "
        "the corrector worsens the object's position in every fold); true / "
        "false mean corrector / none; without a loaded corrector, both falls back to guidance "
        "and corrector to none")
    default_sampler: SamplerPolicy = Field(
        "auto", description="the sampler of a request that does not say: auto (ddim; one "
        "sample at temperature 0, the point forecast; several at temperature 1; the "
        "cross-validated choice, docs/generalisation.md), ddpm or ddim (temperature 1 unless "
        "the request gives one)")
    default_hold: float = Field(
        0.2, ge=0.0, le=1.0, description="metres: a request that does not say holds the "
        "forecast object still until a forecast wrist comes this near it (an object nobody "
        "touches does not move; model.geometry.hold_until_touched; 0.2: the cross-validated "
        "choice, docs/generalisation.md); 0: off")
    corrector_max_t: int = Field(
        100, ge=0, le=999, description="the interaction corrector runs at its schedule's noise "
        "levels up to this original timestep (of 1000; 100: 0, 50 and 100, the "
        "cross-validated choice, docs/physics.md: the same figures as the paper's 500, its 11 "
        "noise levels, for a third of the work; model.correction.scheduled_steps)")
    guidance: str = Field("", description="guidance's settings as KEY=VALUE words over the "
                          "cross-validated default (model.guidance.GuidanceConfig.parse: a "
                          "term's weight such as contact=2, max_t, iterations, floor); empty: "
                          "that default")
    max_past_frames: int = Field(300, description="most past frames a request may send")
    max_batch: int = Field(32, description="most sample rows in one batched network call")
    max_wait_ms: float = Field(0.0, description="how long an idle batcher waits for company "
                               "before a window's first step (windows join running batches "
                               "at every step anyway)")
    queue_size: int = Field(64, description="requests admitted at once; more get 429")
    max_request_bytes: int = Field(4 * 1024 * 1024, description="largest JSON request body")
    max_mesh_bytes: int = Field(20 * 1024 * 1024, description="largest mesh upload")
    max_mesh_vertices: int = Field(200_000, description="most vertices of a mesh upload")
    max_points: int = Field(100_000, description="most points of a point-cloud upload")
    derive_timeout_s: float = Field(20.0, description="longest a mesh or point cloud may take "
                                    "to parse and derive (worker process, killed after)")
    derive_memory_mb: int = Field(1536, description="memory a derivation worker may add")
    derive_workers: int = Field(1, description="derivations run at once")
    store_check_s: float = Field(2.0, description="how often objects held here are checked "
                                 "against the store and saved again if it lost them")
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="comma-separated API keys; empty: no auth")
    shutdown_grace_s: float = Field(20.0, description="SIGTERM: time for in-flight work")
    torch_threads: int = Field(0, description="torch CPU threads (0: torch's default; with "
                               "several workers, the cores shared out among them)")
    workers: int = Field(1, ge=0, description="serving processes on the same two ports, each "
                         "with the model and its share of the cores (0: one per core the "
                         "process may use); more than one lifts a busy service's throughput "
                         "past what one Python process can do (docs/workers.md)")
    worker: int | None = Field(None, description="set by the supervisor for each of its "
                               "workers (its index); leave unset")
    worker_dir: Path | None = Field(None, description="set by the supervisor for its workers "
                                    "(where each marks itself ready); leave unset")
    torchscript: bool = Field(True, description="run the diffusion model's decoder and "
                              "encoder and the corrector's network as frozen TorchScript "
                              "graphs (faster on the CPU, the same answer to rounding; false: "
                              "eager torch)")
    geometry_kernels: bool = Field(True, description="compute the body's markers, the union "
                                   "of its capsules at points and the nearest object point "
                                   "with compiled loops where no gradient is needed (numba; "
                                   "model/body_kernels.py: faster on the CPU, the same values "
                                   "to float32 rounding; false: the torch formulas)")
    gc_freeze: bool = Field(True, description="after the warm-up, keep every object it left "
                            "(modules, model, caches) out of Python's garbage collector "
                            "(gc.freeze), whose full collections walked all of them: pauses "
                            "of about 0.2 s in the middle of a forecast (docs/profile.md)")
    malloc_arenas: int = Field(2, description="glibc malloc arenas (0: glibc's default of 8 "
                               "per core, which lets RSS creep under many threads)")
    log_level: str = Field("INFO", description="logging level")
    tracing: Literal["off", "console", "otlp"] = Field(
        "off", description="OpenTelemetry spans: off, console (JSON lines on stdout) or otlp "
        "(to INTERDIFF_OTLP_ENDPOINT; needs opentelemetry-exporter-otlp-proto-http)")
    otlp_endpoint: str | None = Field(None, description="the OTLP/HTTP traces endpoint "
                                      "(default: the exporter's, localhost:4318)")
    log_format: Literal["text", "json"] = Field("text", description="text or json (one JSON "
                                                 "object per line); each line carries the "
                                                 "request id")

    @field_validator("default_correction", mode="before")
    @classmethod
    def _correction_word(cls, v: object) -> object:
        if isinstance(v, str):
            v = v.strip().lower()
            v = True if v in TRUE_WORDS else False if v in FALSE_WORDS else v
        if isinstance(v, bool):
            return "corrector" if v else "none"
        return v

    @field_validator("guidance")
    @classmethod
    def _guidance_words(cls, v: str) -> str:
        if v.strip():
            from model.guidance import GuidanceConfig  # torch: only when guidance is configured

            GuidanceConfig.parse(v)  # an unknown word fails at start-up, not at a request
        return v

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v: object) -> object:
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return v
