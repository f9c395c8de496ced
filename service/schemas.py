"""HTTP request and response bodies (pydantic); the OpenAPI document is built from them."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class Past(BaseModel):
    model_config = ConfigDict(extra="forbid")
    joints: list[list[list[float]]] = Field(
        description="H x 22 x 3 joint positions (SMPL body-joint order), metres, z up")
    object_rotation: list[list[float]] = Field(description="H x 4 quaternions x y z w")
    object_translation: list[list[float]] = Field(description="H x 3 object positions")


class PredictBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    object_id: str = Field(description="id returned by POST /v1/objects")
    past: Past = Field(description="at least 10 past frames; the last 10 are used")
    horizon: int | None = Field(None, description="future frames (default: server setting)")
    samples: int | None = Field(None, description="independent samples")
    steps: int | None = Field(None, description="reverse diffusion steps")
    correction: bool | None = Field(None, description="interaction correction on or off")
    seed: int | None = Field(None, description="seed for reproducible samples")
    sampler: str | None = Field(None, description='"ddpm" (default: samples from the '
                                "model's distribution) or \"ddim\" (deterministic updates; "
                                "with temperature 0 a point forecast)")
    temperature: float | None = Field(None, description="0 to 1, scales the sampler's noise "
                                      "(default 1)")


class PointsBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    points: list[list[float]] = Field(description="P x 3 surface points, the object's frame")
    name: str | None = None


class FrameOut(BaseModel):
    joints: list[list[float]]
    object_rotation: list[float]
    object_translation: list[float]


class WindowDiagnostics(BaseModel):
    index: int
    first_frame: int
    frames: int
    corrected_steps: list[int]
    reference: str | None
    compute_seconds: float


class PredictResponse(BaseModel):
    frames: list[list[FrameOut]] = Field(description="[sample][frame]")
    windows: list[WindowDiagnostics]
    summary: dict = Field(description="object_id, horizon, samples, steps, correction, seed, "
                          "windows, compute_seconds, model, sampler, temperature, and "
                          "consensus_sample: the index of the medoid sample (closest on "
                          "average to the others)")


class ObjectSummary(BaseModel):
    object_id: str
    name: str
    kind: str
    vertices: int
    faces: int
    surface_points: int
    bounds_min: list[float]
    bounds_max: list[float]
    sdf_resolution: int
    derivation_version: int


class ErrorBody(BaseModel):
    error: str
    field: str | None = None
