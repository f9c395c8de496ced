"""The InterDiff prediction service's Python client: ``Client`` / ``AsyncClient`` over HTTP or
gRPC, ``Past`` / ``Window`` / ``Forecast`` as numpy arrays, readers for the formats motion
comes in (``interdiff_client.readers``) and exports to glTF and GIF / MP4
(``interdiff_client.export``). The ``interdiff`` command line is ``interdiff_client.cli``."""

from interdiff_client.client import AsyncClient, Client, Stream
from interdiff_client.errors import (
    DeadlineExceeded,
    InterDiffError,
    InvalidArgument,
    NotFound,
    ResourceExhausted,
    Unauthenticated,
    Unavailable,
)
from interdiff_client.forecast import JOINT_NAMES, Forecast, Past, PastError, Window
from interdiff_client.readers import read_behave, read_joints, read_npz, read_omomo

__all__ = ["AsyncClient", "Client", "DeadlineExceeded", "Forecast", "InterDiffError",
           "InvalidArgument", "JOINT_NAMES", "NotFound", "Past", "PastError",
           "ResourceExhausted", "Stream", "Unauthenticated", "Unavailable", "Window",
           "read_behave", "read_joints", "read_npz", "read_omomo"]
