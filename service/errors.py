"""The service's errors and the one table from them to HTTP statuses and gRPC codes.

Every failure a caller can cause or meet is a ``ServiceError`` whose message starts with the
field at fault (when there is one). Both transports answer with ``as_service_error(e)``:
a known error keeps its status, an ``ObjectError`` from the model becomes a 422 on its field,
anything else is logged with its traceback and answered as a bare internal error, so no
internal text (module names, numpy messages) reaches a caller.
"""

from __future__ import annotations

import logging
import secrets
from typing import ClassVar

import grpc

from model.objects import ObjectError

log = logging.getLogger(__name__)


class ServiceError(Exception):
    http_status: ClassVar[int] = 500
    grpc_code: ClassVar[grpc.StatusCode] = grpc.StatusCode.INTERNAL

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field

    @property
    def code(self) -> str:
        """The gRPC code's name in lower case, the same word over both transports."""
        return self.grpc_code.name.lower()

    def body(self) -> dict:
        return {"error": str(self), "field": self.field, "code": self.code}


class FieldError(ServiceError):
    """An error about one field of the request, named first: ``FieldError(field, message)``."""

    def __init__(self, field: str | None, message: str) -> None:
        super().__init__(message, field)


class BadRequest(FieldError):
    """A body that cannot be parsed at all (a broken multipart stream)."""

    http_status, grpc_code = 400, grpc.StatusCode.INVALID_ARGUMENT


class InvalidArgument(FieldError, ValueError):
    http_status, grpc_code = 422, grpc.StatusCode.INVALID_ARGUMENT


class OutOfRange(FieldError, ValueError):
    """Valid input on which the model gives no finite answer."""

    http_status, grpc_code = 422, grpc.StatusCode.OUT_OF_RANGE


class TooLarge(FieldError):
    http_status, grpc_code = 413, grpc.StatusCode.INVALID_ARGUMENT


class Unauthenticated(ServiceError):
    http_status, grpc_code = 401, grpc.StatusCode.UNAUTHENTICATED


class UnknownObject(ServiceError, KeyError):
    http_status, grpc_code = 404, grpc.StatusCode.NOT_FOUND

    def __init__(self, object_id: str) -> None:
        shown = object_id if len(object_id) <= 64 else object_id[:64] + "..."
        super().__init__(f"unknown object {shown!r}", "object_id")
        self.object_id = object_id

    def __str__(self) -> str:  # KeyError would quote the message
        return Exception.__str__(self)


class QueueFull(ServiceError):
    http_status, grpc_code = 429, grpc.StatusCode.RESOURCE_EXHAUSTED


class NotReady(ServiceError):
    """The model is not loaded and warm yet, or the service is draining."""

    http_status, grpc_code = 503, grpc.StatusCode.UNAVAILABLE


class StoreUnavailable(ServiceError):
    """The object store cannot be reached (Redis down or timing out)."""

    http_status, grpc_code = 503, grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(ServiceError):
    http_status, grpc_code = 504, grpc.StatusCode.DEADLINE_EXCEEDED


class Cancelled(ServiceError):
    """The client went away or cancelled."""

    http_status, grpc_code = 499, grpc.StatusCode.CANCELLED


class Internal(ServiceError):
    pass


def as_service_error(e: BaseException) -> ServiceError:
    if isinstance(e, ServiceError):
        return e
    if isinstance(e, ObjectError):
        return InvalidArgument(e.field, e.message)
    log.error("unexpected error", exc_info=e)
    return Internal(f"internal error ({type(e).__name__}); the server log has the details")


def check_api_key(authorization: bytes | str | None, keys: list[str]) -> None:
    """The one API-key check of both transports: ``Authorization: Bearer <key>``.

    Compared as bytes in constant time, so a header of any bytes is a refusal, never a crash.
    """
    if not keys:
        return
    raw = authorization.encode("utf-8", "surrogateescape") if isinstance(authorization, str) \
        else (authorization or b"")
    scheme, _, token = raw.partition(b" ")
    ok = scheme.lower() == b"bearer" and any(
        secrets.compare_digest(token.strip(), k.encode()) for k in keys)
    if not ok:
        raise Unauthenticated("missing or wrong API key (Authorization: Bearer <key>)")
