"""API errors: one exception type and the handlers that turn everything into ErrorBody.

Route code raises ``ApiError(code, message, detail)``; the status comes from
``api_schema.errors.ERROR_STATUS``. Validation errors, unknown routes and unexpected
exceptions are mapped to the same ``{code, message, detail}`` body.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from api_schema.errors import ERROR_STATUS, ErrorBody, ErrorCode

log = logging.getLogger(__name__)


class ServiceError(Exception):
    """Root exception of the service package."""


class ApiError(ServiceError):
    """An error with a documented code; becomes an HTTP response with an ErrorBody."""

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        detail: Any = None,
        *,
        status: int | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.detail = detail
        self.status = status or ERROR_STATUS[code]
        self.headers = headers

    def body(self) -> ErrorBody:
        return ErrorBody(code=self.code.value, message=self.message, detail=self.detail)


def error_response(err: ApiError) -> JSONResponse:
    return JSONResponse(
        err.body().model_dump(mode="json"), status_code=err.status, headers=err.headers
    )


_STATUS_CODES: dict[int, ErrorCode] = {
    400: ErrorCode.invalid_request,
    401: ErrorCode.unauthorized,
    404: ErrorCode.not_found,
    405: ErrorCode.method_not_allowed,
    413: ErrorCode.upload_too_large,
    415: ErrorCode.unsupported_media_type,
    422: ErrorCode.validation_error,
}


def _clean_validation_errors(errors: Any) -> list[dict[str, Any]]:
    out = []
    for e in errors:
        item = {"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": e.get("type")}
        out.append(item)
    return out


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        err = ApiError(
            ErrorCode.validation_error,
            "the request is invalid",
            {"errors": _clean_validation_errors(exc.errors())},
        )
        return error_response(err)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODES.get(
            exc.status_code,
            ErrorCode.internal_error if exc.status_code >= 500 else ErrorCode.invalid_request,
        )
        message = str(exc.detail) if exc.detail else code.value.replace("_", " ")
        return error_response(
            ApiError(code, message, None, status=exc.status_code, headers=dict(exc.headers or {}))
        )

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error: %s", exc)
        return error_response(ApiError(ErrorCode.internal_error, "internal server error"))
