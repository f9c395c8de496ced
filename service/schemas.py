"""HTTP request and response bodies (pydantic); the OpenAPI document is built from them.

The request bodies carry the service's limits (frames, horizon, samples, steps, points), so
they are built from the settings by ``request_models``: the document then states the limits
this server enforces, and pydantic refuses a request over them before any work starts.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from model.hoi import NUM_JOINTS, PAST
from model.objects import MAX_COORDINATE_M, OBJECT_ID_PATTERN
from service.engine import MAX_COORDINATE_M as MAX_PAST_VALUE
from service.engine import RolloutSummary, default_steps
from service.settings import Settings

Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
Value = Annotated[float, Field(ge=-MAX_PAST_VALUE, le=MAX_PAST_VALUE)]
Vec3 = Annotated[list[Value], Field(min_length=3, max_length=3)]
Quaternion = Annotated[list[Value], Field(min_length=4, max_length=4)]
Pose = Annotated[list[Vec3], Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS)]
Point = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
OBJECT_ID = Field(pattern=OBJECT_ID_PATTERN, max_length=28,
                  description="id returned by POST /v1/objects",
                  examples=["obj_0123456789abcdef01234567"])


# How many of a past's frames the model reads: model info says (a longer past reads more).
READ_FRAMES = ("the model reads the last limits.context_frames of them "
               f"(GET /v2/models/interdiff; {PAST} for the shipped model)")


def request_models(s: Settings) -> tuple[type[BaseModel], type[BaseModel]]:
    """(PredictBody, PointsBody) with this server's limits in their schema."""
    h_min, h_max = PAST, s.max_past_frames

    class Past(BaseModel):
        model_config = ConfigDict(extra="forbid", strict=True)
        joints: list[Pose] = Field(
            description=f"H x {NUM_JOINTS} x 3 joint positions (SMPL body-joint order), "
            f"metres, z up; {PAST} <= H <= {s.max_past_frames}; {READ_FRAMES}",
            min_length=h_min, max_length=h_max)
        object_rotation: list[Quaternion] = Field(
            description="H x 4 object rotations as quaternions x y z w (normalised here)",
            min_length=h_min, max_length=h_max)
        object_translation: list[Vec3] = Field(description="H x 3 object positions, metres",
                                               min_length=h_min, max_length=h_max)

    class PredictBody(BaseModel):
        model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [{
            "object_id": "obj_0123456789abcdef01234567",
            "past": {"joints": [[[0.0, 0.0, 0.9]] * NUM_JOINTS] * PAST,
                     "object_rotation": [[0.0, 0.0, 0.0, 1.0]] * PAST,
                     "object_translation": [[0.4, 0.0, 0.8]] * PAST},
            "horizon": 25, "samples": 1}]})
        object_id: str = OBJECT_ID
        past: Past = Field(description=f"at least {PAST} past frames; {READ_FRAMES}")
        horizon: int | None = Field(None, ge=1, le=s.max_horizon, description=(
            f"future frames (default {s.default_horizon})"))
        samples: int | None = Field(None, ge=1, le=s.max_samples, description=(
            f"independent samples (default {s.default_samples})"))
        steps: int | None = Field(None, ge=1, le=min(s.max_steps, 1000), description=(
            f"reverse diffusion steps (default {default_steps(s, 'ddim', 0.0)} for a "
            f"deterministic forecast, DDIM at temperature 0: one sample by default; "
            f"{default_steps(s, 'ddim', 1.0)} for DDIM samples at a temperature above 0: "
            f"several by default; {default_steps(s, 'ddpm', 1.0)} for DDPM)"))
        correction: Literal[True, False, "none", "corrector", "guidance", "both"] | None = Field(
            None, description='what corrects the forecast: "corrector" (the interaction '
            'corrector), "guidance" (physics guidance: penetration, the floor, the held '
            'object), "both" (the corrector, then guidance) or "none"; true / false mean '
            f'"corrector" / "none" (default {s.default_correction})')
        seed: int | None = Field(None, ge=0, lt=2**63, description="seed for reproducible "
                                 "samples (default: random, echoed in the summary)")
        sampler: Literal["ddpm", "ddim"] | None = Field(
            None, description='"ddpm" (samples from the model\'s distribution) or "ddim" '
            '(deterministic updates; with temperature 0 a point forecast); default '
            f'{s.default_sampler}' + (' (ddim; one sample at temperature 0, the point '
            'forecast; several at temperature 1)' if s.default_sampler == "auto" else ""))
        temperature: float | None = Field(None, ge=0.0, le=1.0, description="0 to 1, scales "
                                          "the sampler's noise (default 1, or 0 for the "
                                          "point forecast)")
        hold: float | None = Field(None, ge=0.0, le=1.0, description=(
            "metres: the forecast object stays at its last pose until a forecast wrist comes "
            f"this near it; 0: off (default {s.default_hold:g})"))
        pace: float | None = Field(None, gt=0.0, le=1.0, description=(
            "each window after the first played at this fraction of the speed it was "
            f"forecast at; 1: off (default {s.point_pace:g} for a deterministic forecast, DDIM "
            "at temperature 0, and 1 for sampled ones)"))
        blend: bool | None = Field(None, description=(
            "the first 100 frames drawn toward the direct long-horizon forecaster's forecast "
            "of the past (frame t by t / 100); true needs the forecaster loaded (GET "
            "/v2/models/interdiff: direct); default for a deterministic forecast, DDIM at "
            + {"never": "temperature 0, false", "always": "temperature 0, true",
               "long": "temperature 0, true when its horizon is over the forecaster's 100 "
               "frames"}[s.point_blend] + "; false for sampled ones"))

    class PointsBody(BaseModel):
        model_config = ConfigDict(extra="forbid", strict=True, json_schema_extra={"examples": [{
            "points": [[x, y, z] for x in (-0.15, 0.15) for y in (-0.15, 0.15)
                       for z in (-0.15, 0.15)], "name": "box"}]})
        points: list[Point] = Field(min_length=4, max_length=s.max_points, description=(
            f"P x 3 surface points in the object's own frame, metres; 4 <= P <= "
            f"{s.max_points}"))
        name: str | None = Field(None, max_length=200)

    return PredictBody, PointsBody


class FrameOut(BaseModel):
    joints: list[list[float]] = Field(description="22 x 3 joint positions, metres")
    object_rotation: list[float] = Field(description="quaternion x y z w")
    object_translation: list[float]


class SamplePlausibility(BaseModel):
    """One sample's plausibility over a window, in the caller's frame (floor at z = 0)."""

    body_into_object_mm: float = Field(description="deepest body surface point inside the "
                                       "object (its SDF grid)")
    hand_inside_object_pct: float = Field(description="share of the hands' surface points "
                                          "inside the object, mean over the frames")
    object_into_body_mm: float = Field(description="deepest object point inside the body")
    object_inside_body_pct: float = Field(description="share of the object's points inside "
                                          "the body, mean over the frames")
    ground_penetration_mm: float = Field(description="deepest body point below z = 0")
    hand_contact: bool = Field(description="a hand marker touches the object in some frame")
    contact_marker: str | None = Field(description="the hand marker most often in contact")
    foot_skating_pct: float = Field(description="share of the frames with a foot on the "
                                    "ground (below 7 cm) in which it slides faster than "
                                    "0.3 m/s")


class WindowDiagnostics(BaseModel):
    index: int
    first_frame: int
    frames: int
    corrected_steps: list[int]
    reference: str | None
    compute_seconds: float
    plausibility: list[SamplePlausibility] = Field(description="[sample]")


class PredictResponse(BaseModel):
    frames: list[list[FrameOut]] = Field(description="[sample][frame]")
    windows: list[WindowDiagnostics]
    summary: RolloutSummary


class ObjectSummary(BaseModel):
    object_id: str
    name: str
    kind: Literal["mesh", "points"]
    vertices: int
    faces: int
    surface_points: int
    bounds_min: list[float]
    bounds_max: list[float]
    sdf_resolution: int
    derivation_version: int


class ObjectShape(BaseModel):
    object_id: str
    kind: Literal["mesh", "points"]
    vertices: list[list[float]] = Field(description="V x 3, the object's own frame, metres")
    faces: list[list[int]] | None = Field(description="F x 3 vertex indices; null for points")


class ErrorBody(BaseModel):
    """Every 4xx and 5xx answer of the HTTP API."""

    error: str = Field(description="what is wrong, starting with the field at fault")
    field: str | None = Field(None, description="the request field at fault, when one is")
    code: str = Field(description="the gRPC status code of the same error, in lower case "
                      "(invalid_argument, not_found, resource_exhausted, unavailable, ...)")


class Health(BaseModel):
    ready: bool
    draining: bool
