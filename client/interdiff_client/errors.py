"""Typed errors: one class per status the service answers, the same over HTTP and gRPC.

The service names its errors by their gRPC code in lower case (``invalid_argument``,
``not_found``, ...): over HTTP in the error body's ``code``, over gRPC as the status code.
The field at fault comes in the body's ``field`` (HTTP) or the ``interdiff-field`` trailing
metadata (gRPC).
"""

from __future__ import annotations


class InterDiffError(Exception):
    """Any error the service answered (or a transport failure, as ``Unavailable``).

    Attributes:
        message: the service's text, starting with the field at fault when there is one.
        code: the gRPC code's name in lower case, the same word over both transports.
        field: the request field at fault, or None.
        status: the HTTP status (the one the service uses for this code over gRPC).
    """

    code = "unknown"
    status = 500
    retryable = False

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class InvalidArgument(InterDiffError):
    """A request the service refused: the field named is wrong (422, 400 or 413)."""

    code, status = "invalid_argument", 422


class OutOfRange(InterDiffError):
    """Valid input on which the model gives no finite answer (422)."""

    code, status = "out_of_range", 422


class Unauthenticated(InterDiffError):
    code, status = "unauthenticated", 401


class NotFound(InterDiffError):
    """An unknown object id (404)."""

    code, status = "not_found", 404


class ResourceExhausted(InterDiffError):
    """The service's queue is full (429); retried with backoff."""

    code, status, retryable = "resource_exhausted", 429, True


class Unavailable(InterDiffError):
    """The service is not ready, draining, its object store is down, or it cannot be
    reached (503); retried with backoff."""

    code, status, retryable = "unavailable", 503, True


class DeadlineExceeded(InterDiffError):
    code, status = "deadline_exceeded", 504


class Cancelled(InterDiffError):
    code, status = "cancelled", 499


class Internal(InterDiffError):
    code, status = "internal", 500


BY_CODE: dict[str, type[InterDiffError]] = {c.code: c for c in (
    InvalidArgument, OutOfRange, Unauthenticated, NotFound, ResourceExhausted, Unavailable,
    DeadlineExceeded, Cancelled, Internal)}
BY_STATUS: dict[int, type[InterDiffError]] = {400: InvalidArgument, 413: InvalidArgument,
                                              **{c.status: c for c in BY_CODE.values()}}


def from_code(code: str, message: str, field: str | None = None) -> InterDiffError:
    return BY_CODE.get(code, InterDiffError)(message, field)
