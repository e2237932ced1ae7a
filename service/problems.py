"""RFC 9457 problem details: the error model of every 4xx/5xx answer, and its OpenAPI documentation."""

from __future__ import annotations

import errno
import json
import logging
import math
import re
import uuid
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("sysid.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_BASE = "https://sysid.example/problems/"


class FieldError(BaseModel):
    """One field-level error: where (``loc``), what (``msg``), which rule (``type``)."""

    model_config = ConfigDict(extra="allow")
    loc: list[str | int] = Field(default_factory=list)
    msg: str
    type: str = "value_error"


class Problem(BaseModel):
    """An RFC 9457 problem document."""

    model_config = ConfigDict(extra="allow")
    type: str = Field("about:blank", description="URI identifying the problem type.")
    title: str = Field(description="Short summary, fixed per type.")
    status: int = Field(description="HTTP status code.")
    detail: str | None = Field(None, description="What went wrong in this occurrence, for a person.")
    instance: str | None = None
    errors: list[FieldError] | None = Field(None, description="Field-level errors (validation).")
    error_id: str | None = Field(None, description="Server errors: the id the details were logged under.")


class ProblemError(Exception):
    """Raise from a route to answer with a problem document."""

    def __init__(
        self,
        status: int,
        title: str,
        detail: str | None = None,
        *,
        type_: str | None = None,
        errors: list[dict[str, Any]] | None = None,
        headers: dict[str, str] | None = None,
        **extensions: Any,
    ) -> None:
        super().__init__(detail or title)
        self.status = status
        self.title = title
        self.detail = detail
        self.type = type_ or (TYPE_BASE + title.lower().replace(" ", "-"))
        self.errors = errors
        self.headers = headers
        self.extensions = extensions

    def to_dict(self) -> dict[str, Any]:
        return problem_body(
            self.status, self.title, self.detail, type_=self.type, errors=self.errors, **self.extensions
        )


def problem_body(
    status: int,
    title: str,
    detail: str | None = None,
    *,
    type_: str = "about:blank",
    errors: list[dict[str, Any]] | None = None,
    **ext: Any,
) -> dict[str, Any]:
    body: dict[str, Any] = {"type": type_, "title": title, "status": status}
    if detail:
        body["detail"] = detail
    if errors:
        body["errors"] = errors
    body.update(ext)
    return body


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as strings and lone surrogates escaped (always renderable)."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value.encode("utf-8", "backslashreplace").decode("utf-8")
    if isinstance(value, dict):
        return {_json_safe(str(k)): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


class ProblemJSONResponse(JSONResponse):
    """``application/problem+json`` that renders whatever a problem carries (NaN, lone surrogates).

    An error answer must never fail to render: the input echoed in a validation error may be a
    non-finite number or a string that is not valid Unicode.
    """

    media_type = PROBLEM_MEDIA_TYPE

    def render(self, content: Any) -> bytes:
        return json.dumps(
            _json_safe(jsonable_encoder(content)), ensure_ascii=False, allow_nan=False, separators=(",", ":")
        ).encode("utf-8")


def problem_response(
    status: int,
    title: str,
    detail: str | None = None,
    *,
    type_: str = "about:blank",
    headers: dict[str, str] | None = None,
    errors: list[dict[str, Any]] | None = None,
    **ext: Any,
) -> JSONResponse:
    body = problem_body(status, title, detail, type_=type_, errors=errors, **ext)
    return ProblemJSONResponse(body, status_code=status, headers=headers)


def clean_errors(errors: Any) -> list[dict[str, Any]]:
    """FastAPI/pydantic error entries without the non-JSON bits (``ctx`` exceptions, ``url``)."""
    out = []
    for e in errors:
        entry = {"loc": list(e.get("loc", [])), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        ctx = e.get("ctx") or {}
        if entry["type"] == "json_invalid" and ctx.get("error"):
            # FastAPI's loc is ["body", <character offset>]; say what the decoder said and where
            pos = entry["loc"][1] if len(entry["loc"]) > 1 else None
            entry["msg"] = f"the body is not valid JSON: {ctx['error']}" + (
                f" (at character {pos})" if isinstance(pos, int) else ""
            )
        if "input" in e and isinstance(e["input"], (str, int, float, bool, type(None))):
            value = e["input"]
            if isinstance(value, float) and not math.isfinite(value):
                value = str(value)  # NaN / Infinity have no JSON spelling
            entry["input"] = value
        out.append(entry)
    return out


_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not found",
    405: "Method not allowed",
    406: "Not acceptable",
    409: "Conflict",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
    507: "Insufficient storage",
}


def install_problem_handlers(app: FastAPI) -> None:
    """Answer every error as ``application/problem+json`` (validation, HTTP errors, crashes)."""

    @app.exception_handler(ProblemError)
    async def _on_problem(request: Request, exc: ProblemError) -> JSONResponse:
        return ProblemJSONResponse(exc.to_dict(), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _on_422(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = clean_errors(exc.errors())
        wrong_type = _not_json_body(request, errors)
        if wrong_type is not None:
            return wrong_type
        detail = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors[:5])
        return problem_response(
            422, "Request validation failed", detail, type_=TYPE_BASE + "validation-failed", errors=errors
        )

    @app.exception_handler(StarletteHTTPException)
    async def _on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        title = _TITLES.get(exc.status_code, "Error")
        detail = exc.detail if isinstance(exc.detail, str) and exc.detail != title else None
        headers = dict(getattr(exc, "headers", None) or {})
        type_ = "about:blank"
        if exc.status_code == 405:
            allowed = _allowed_methods(request)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
                detail = f"{request.method} is not allowed on {request.url.path}; allowed: {headers['Allow']}"
        elif exc.status_code == 400 and detail == "There was an error parsing the body":
            detail = _body_parse_detail(exc.__cause__)
            type_ = TYPE_BASE + "unparseable-body"
        return problem_response(exc.status_code, title, detail, type_=type_, headers=headers or None)

    @app.exception_handler(OSError)
    async def _on_os_error(request: Request, exc: OSError) -> JSONResponse:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            error_id = _log_with_id(request, exc, "storage full")
            return problem_response(
                507,
                "Insufficient storage",
                "the server's storage is full; nothing was stored, retry later",
                type_=TYPE_BASE + "insufficient-storage",
                headers={"Retry-After": "60"},
                error_id=error_id,
            )
        return _internal_error(request, exc)

    @app.exception_handler(Exception)
    async def _on_crash(request: Request, exc: Exception) -> JSONResponse:
        return _internal_error(request, exc)


def _log_with_id(request: Request, exc: BaseException, what: str) -> str:
    """Log ``exc`` with its traceback under a new error id (what a client may quote); returns the id."""
    error_id = "err_" + uuid.uuid4().hex[:16]
    log.error("%s on %s %s [error_id=%s]", what, request.method, request.url.path, error_id,
              exc_info=(type(exc), exc, exc.__traceback__))
    return error_id


def _internal_error(request: Request, exc: BaseException) -> JSONResponse:
    """The ``500`` problem: an ``error_id`` for the client, the traceback in the log under it."""
    error_id = _log_with_id(request, exc, "unhandled error")
    return problem_response(
        500,
        "Internal server error",
        f"The server failed to answer this request; the error was logged under {error_id}.",
        type_=TYPE_BASE + "internal-error",
        error_id=error_id,
    )


def _allowed_methods(request: Request) -> list[str]:
    """Every method the API documents at this path (Starlette's 405 names only the first route's).

    Read from the OpenAPI document (the contract), so ``Allow`` always agrees with it; GET implies HEAD.
    """
    patterns = getattr(request.app.state, "allow_patterns", None)
    if patterns is None:
        patterns = []
        for template, item in request.app.openapi().get("paths", {}).items():
            regex = re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template))
            methods = {m.upper() for m in item if m in ("get", "put", "post", "delete", "patch", "options")}
            if "GET" in methods:
                methods.add("HEAD")
            patterns.append((template.count("{"), re.compile(regex + "$"), methods))
        request.app.state.allow_patterns = sorted(patterns, key=lambda p: p[0])
        patterns = request.app.state.allow_patterns
    path = request.url.path
    # the most specific template wins: /v1/jobs/batch is that path, not /v1/jobs/{job_id}
    matches = [(n, m) for n, rx, m in patterns if rx.match(path)]
    return sorted(set().union(*[m for n, m in matches if n == matches[0][0]])) if matches else []


def _body_parse_detail(cause: BaseException | None) -> str:
    """What went wrong when the JSON decoder itself failed (FastAPI hides it behind a generic 400)."""
    if isinstance(cause, RecursionError):
        return "the JSON body is nested too deeply to parse (arrays/objects more than ~1000 levels deep)"
    if isinstance(cause, ValueError) and "digits" in str(cause):
        return f"the JSON body has an integer that is too long to parse: {cause}"
    if isinstance(cause, UnicodeDecodeError):
        return f"the JSON body is not UTF-8 text: {cause}"
    if cause is not None:
        return f"the request body could not be parsed: {type(cause).__name__}: {cause}"
    return "the request body could not be parsed"


def _not_json_body(request: Request, errors: list[dict[str, Any]]) -> JSONResponse | None:
    """415 instead of "Input should be a valid dictionary" when a JSON route got another content type."""
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype == "application/json" or ctype.endswith("+json"):
        return None
    if any(e["loc"] == ["body"] and e["type"] in ("model_attributes_type", "dict_type") for e in errors):
        return problem_response(
            415,
            "Unsupported media type",
            f"{request.method} {request.url.path} takes a JSON body; send it with "
            f"content-type application/json (got {ctype or 'no content type'!r})",
            type_=TYPE_BASE + "unsupported-media-type",
        )
    return None


def patch_openapi(app: FastAPI, extra_models: tuple[type[BaseModel], ...] = ()) -> None:
    """Document every error answer as ``application/problem+json`` with the ``Problem`` schema.

    ``extra_models`` are added to ``components.schemas`` (models referenced only from ``openapi_extra``).
    """
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=app.openapi_tags,
        )
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        problem_schema = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in problem_schema.pop("$defs", {}).items():
            schemas[name] = sub
        schemas["Problem"] = problem_schema
        for model in extra_models:
            sub = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, inner in sub.pop("$defs", {}).items():
                schemas.setdefault(name, inner)
            schemas[model.__name__] = sub
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        ref = {"$ref": "#/components/schemas/Problem"}
        for path_item in spec.get("paths", {}).values():
            for op in path_item.values():
                if not isinstance(op, dict) or "responses" not in op:
                    continue
                responses = op["responses"]
                codes = set(responses) | {"422", "500"}
                if "requestBody" in op:  # unparseable (400), too large (413), another media type (415)
                    codes |= {"400", "413", "415"}
                for code in sorted(codes):
                    if code.startswith(("4", "5")):
                        entry = responses.setdefault(code, {"description": _TITLES.get(int(code), "Error")})
                        entry["content"] = {PROBLEM_MEDIA_TYPE: {"schema": ref}}
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
