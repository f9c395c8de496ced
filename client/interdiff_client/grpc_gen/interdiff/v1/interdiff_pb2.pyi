from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Frame(_message.Message):
    __slots__ = ("joints", "object_rotation", "object_translation")
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    OBJECT_ROTATION_FIELD_NUMBER: _ClassVar[int]
    OBJECT_TRANSLATION_FIELD_NUMBER: _ClassVar[int]
    joints: _containers.RepeatedScalarFieldContainer[float]
    object_rotation: _containers.RepeatedScalarFieldContainer[float]
    object_translation: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, joints: _Optional[_Iterable[float]] = ..., object_rotation: _Optional[_Iterable[float]] = ..., object_translation: _Optional[_Iterable[float]] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("object_id", "past", "horizon", "samples", "steps", "correction", "seed", "sampler", "temperature", "correction_mode", "hold", "pace", "blend")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    PAST_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CORRECTION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    CORRECTION_MODE_FIELD_NUMBER: _ClassVar[int]
    HOLD_FIELD_NUMBER: _ClassVar[int]
    PACE_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    past: _containers.RepeatedCompositeFieldContainer[Frame]
    horizon: int
    samples: int
    steps: int
    correction: bool
    seed: int
    sampler: str
    temperature: float
    correction_mode: str
    hold: float
    pace: float
    blend: bool
    def __init__(self, object_id: _Optional[str] = ..., past: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ..., horizon: _Optional[int] = ..., samples: _Optional[int] = ..., steps: _Optional[int] = ..., correction: _Optional[bool] = ..., seed: _Optional[int] = ..., sampler: _Optional[str] = ..., temperature: _Optional[float] = ..., correction_mode: _Optional[str] = ..., hold: _Optional[float] = ..., pace: _Optional[float] = ..., blend: _Optional[bool] = ...) -> None: ...

class Sample(_message.Message):
    __slots__ = ("frames",)
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    frames: _containers.RepeatedCompositeFieldContainer[Frame]
    def __init__(self, frames: _Optional[_Iterable[_Union[Frame, _Mapping]]] = ...) -> None: ...

class SamplePlausibility(_message.Message):
    __slots__ = ("body_into_object_mm", "hand_inside_object_pct", "object_into_body_mm", "object_inside_body_pct", "ground_penetration_mm", "hand_contact", "contact_marker", "foot_skating_pct")
    BODY_INTO_OBJECT_MM_FIELD_NUMBER: _ClassVar[int]
    HAND_INSIDE_OBJECT_PCT_FIELD_NUMBER: _ClassVar[int]
    OBJECT_INTO_BODY_MM_FIELD_NUMBER: _ClassVar[int]
    OBJECT_INSIDE_BODY_PCT_FIELD_NUMBER: _ClassVar[int]
    GROUND_PENETRATION_MM_FIELD_NUMBER: _ClassVar[int]
    HAND_CONTACT_FIELD_NUMBER: _ClassVar[int]
    CONTACT_MARKER_FIELD_NUMBER: _ClassVar[int]
    FOOT_SKATING_PCT_FIELD_NUMBER: _ClassVar[int]
    body_into_object_mm: float
    hand_inside_object_pct: float
    object_into_body_mm: float
    object_inside_body_pct: float
    ground_penetration_mm: float
    hand_contact: bool
    contact_marker: str
    foot_skating_pct: float
    def __init__(self, body_into_object_mm: _Optional[float] = ..., hand_inside_object_pct: _Optional[float] = ..., object_into_body_mm: _Optional[float] = ..., object_inside_body_pct: _Optional[float] = ..., ground_penetration_mm: _Optional[float] = ..., hand_contact: _Optional[bool] = ..., contact_marker: _Optional[str] = ..., foot_skating_pct: _Optional[float] = ...) -> None: ...

class WindowDiagnostics(_message.Message):
    __slots__ = ("index", "first_frame", "frames", "corrected_steps", "reference", "compute_seconds", "plausibility")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    FIRST_FRAME_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    CORRECTED_STEPS_FIELD_NUMBER: _ClassVar[int]
    REFERENCE_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    PLAUSIBILITY_FIELD_NUMBER: _ClassVar[int]
    index: int
    first_frame: int
    frames: int
    corrected_steps: _containers.RepeatedScalarFieldContainer[int]
    reference: str
    compute_seconds: float
    plausibility: _containers.RepeatedCompositeFieldContainer[SamplePlausibility]
    def __init__(self, index: _Optional[int] = ..., first_frame: _Optional[int] = ..., frames: _Optional[int] = ..., corrected_steps: _Optional[_Iterable[int]] = ..., reference: _Optional[str] = ..., compute_seconds: _Optional[float] = ..., plausibility: _Optional[_Iterable[_Union[SamplePlausibility, _Mapping]]] = ...) -> None: ...

class Window(_message.Message):
    __slots__ = ("diagnostics", "samples")
    DIAGNOSTICS_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    diagnostics: WindowDiagnostics
    samples: _containers.RepeatedCompositeFieldContainer[Sample]
    def __init__(self, diagnostics: _Optional[_Union[WindowDiagnostics, _Mapping]] = ..., samples: _Optional[_Iterable[_Union[Sample, _Mapping]]] = ...) -> None: ...

class Summary(_message.Message):
    __slots__ = ("object_id", "horizon", "samples", "steps", "correction", "seed", "windows", "compute_seconds", "model", "consensus_sample", "sampler", "temperature", "correction_mode", "hold", "pace", "blend")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    CORRECTION_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_SECONDS_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    CONSENSUS_SAMPLE_FIELD_NUMBER: _ClassVar[int]
    SAMPLER_FIELD_NUMBER: _ClassVar[int]
    TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    CORRECTION_MODE_FIELD_NUMBER: _ClassVar[int]
    HOLD_FIELD_NUMBER: _ClassVar[int]
    PACE_FIELD_NUMBER: _ClassVar[int]
    BLEND_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    horizon: int
    samples: int
    steps: int
    correction: bool
    seed: int
    windows: int
    compute_seconds: float
    model: str
    consensus_sample: int
    sampler: str
    temperature: float
    correction_mode: str
    hold: float
    pace: float
    blend: bool
    def __init__(self, object_id: _Optional[str] = ..., horizon: _Optional[int] = ..., samples: _Optional[int] = ..., steps: _Optional[int] = ..., correction: _Optional[bool] = ..., seed: _Optional[int] = ..., windows: _Optional[int] = ..., compute_seconds: _Optional[float] = ..., model: _Optional[str] = ..., consensus_sample: _Optional[int] = ..., sampler: _Optional[str] = ..., temperature: _Optional[float] = ..., correction_mode: _Optional[str] = ..., hold: _Optional[float] = ..., pace: _Optional[float] = ..., blend: _Optional[bool] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("samples", "windows", "summary")
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    samples: _containers.RepeatedCompositeFieldContainer[Sample]
    windows: _containers.RepeatedCompositeFieldContainer[WindowDiagnostics]
    summary: Summary
    def __init__(self, samples: _Optional[_Iterable[_Union[Sample, _Mapping]]] = ..., windows: _Optional[_Iterable[_Union[WindowDiagnostics, _Mapping]]] = ..., summary: _Optional[_Union[Summary, _Mapping]] = ...) -> None: ...

class PredictStreamResponse(_message.Message):
    __slots__ = ("window", "summary")
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    SUMMARY_FIELD_NUMBER: _ClassVar[int]
    window: Window
    summary: Summary
    def __init__(self, window: _Optional[_Union[Window, _Mapping]] = ..., summary: _Optional[_Union[Summary, _Mapping]] = ...) -> None: ...

class MeshFile(_message.Message):
    __slots__ = ("data", "format")
    DATA_FIELD_NUMBER: _ClassVar[int]
    FORMAT_FIELD_NUMBER: _ClassVar[int]
    data: bytes
    format: str
    def __init__(self, data: _Optional[bytes] = ..., format: _Optional[str] = ...) -> None: ...

class PointCloud(_message.Message):
    __slots__ = ("xyz",)
    XYZ_FIELD_NUMBER: _ClassVar[int]
    xyz: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, xyz: _Optional[_Iterable[float]] = ...) -> None: ...

class RegisterObjectRequest(_message.Message):
    __slots__ = ("mesh", "points", "name")
    MESH_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    mesh: MeshFile
    points: PointCloud
    name: str
    def __init__(self, mesh: _Optional[_Union[MeshFile, _Mapping]] = ..., points: _Optional[_Union[PointCloud, _Mapping]] = ..., name: _Optional[str] = ...) -> None: ...

class GetObjectRequest(_message.Message):
    __slots__ = ("object_id",)
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    def __init__(self, object_id: _Optional[str] = ...) -> None: ...

class ObjectSummary(_message.Message):
    __slots__ = ("object_id", "name", "kind", "vertices", "faces", "surface_points", "bounds_min", "bounds_max", "sdf_resolution", "derivation_version")
    OBJECT_ID_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    VERTICES_FIELD_NUMBER: _ClassVar[int]
    FACES_FIELD_NUMBER: _ClassVar[int]
    SURFACE_POINTS_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_MIN_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_MAX_FIELD_NUMBER: _ClassVar[int]
    SDF_RESOLUTION_FIELD_NUMBER: _ClassVar[int]
    DERIVATION_VERSION_FIELD_NUMBER: _ClassVar[int]
    object_id: str
    name: str
    kind: str
    vertices: int
    faces: int
    surface_points: int
    bounds_min: _containers.RepeatedScalarFieldContainer[float]
    bounds_max: _containers.RepeatedScalarFieldContainer[float]
    sdf_resolution: int
    derivation_version: int
    def __init__(self, object_id: _Optional[str] = ..., name: _Optional[str] = ..., kind: _Optional[str] = ..., vertices: _Optional[int] = ..., faces: _Optional[int] = ..., surface_points: _Optional[int] = ..., bounds_min: _Optional[_Iterable[float]] = ..., bounds_max: _Optional[_Iterable[float]] = ..., sdf_resolution: _Optional[int] = ..., derivation_version: _Optional[int] = ...) -> None: ...
