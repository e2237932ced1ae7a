"""Request bodies: reading one within a size limit (413 beyond it), and the route class for JSON bodies.

FastAPI reads a JSON body whole before any dependency runs, so the limit on JSON bodies sits in the
route: ``JSONBodyRoute`` reads the body within ``SYSID_MAX_JSON_BODY_BYTES`` (``read_body``, as record
uploads do within ``SYSID_MAX_UPLOAD_BYTES``) and hands FastAPI a request that replays it. Routes that
read their own body (the record upload) are left alone.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Coroutine
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Request, Response
from fastapi.routing import APIRoute
from starlette.types import Message

from service.auth import check_headers, is_open
from service.ingest.stream import BodyFeed
from service.problems import TYPE_BASE, ProblemError


def _too_large(detail: str, limit: int) -> ProblemError:
    return ProblemError(413, "Content too large", detail, type_=TYPE_BASE + "too-large", limit_bytes=limit)


async def read_body(request: Request, limit: int, setting: str) -> bytes:
    """The request body if it is at most ``limit`` bytes, else a 413 problem naming ``setting``.

    A declared ``Content-Length`` over the limit is refused before reading; otherwise at most ``limit``
    bytes (plus one chunk) are read before refusing.
    """
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise _too_large(f"the body is {declared} bytes; the limit is {limit} ({setting})", limit)
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise _too_large(f"the body exceeds the limit of {limit} bytes ({setting})", limit)
        chunks.append(chunk)
    return b"".join(chunks)


@asynccontextmanager
async def upload_slot(app: Any, limit: int, retry_after_s: int = 2) -> AsyncIterator[None]:
    """Hold one of ``limit`` upload slots of ``app`` while the block runs, else a 503 with Retry-After.

    Uploads parse in threads and hold their body and arrays in memory: bounding how many run at once
    bounds the API's memory (``SYSID_MAX_CONCURRENT_UPLOADS``). The count lives on the event loop's
    thread (``app.state``), so no lock is needed.
    """
    active = getattr(app.state, "active_uploads", 0)
    if active >= limit:
        raise ProblemError(
            503,
            "Service unavailable",
            f"{active} uploads are in progress, the limit (SYSID_MAX_CONCURRENT_UPLOADS); retry shortly",
            type_=TYPE_BASE + "too-many-uploads",
            headers={"Retry-After": str(retry_after_s)},
        )
    app.state.active_uploads = active + 1
    try:
        yield
    finally:
        app.state.active_uploads -= 1


async def read_body_into(request: Request, limit: int, setting: str) -> bytearray:
    """The request body as a bytearray, read as ``read_body`` does (413 beyond ``limit``).

    Sized from a declared ``Content-Length`` and filled in place, so a large upload is held once, not
    twice as a list of chunks plus their join.
    """
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise _too_large(f"the body is {declared} bytes; the limit is {limit} ({setting})", limit)
    buf = bytearray(int(declared)) if declared and declared.isdigit() else bytearray()
    size = 0
    async for chunk in request.stream():
        end = size + len(chunk)
        if end > limit:
            raise _too_large(f"the body exceeds the limit of {limit} bytes ({setting})", limit)
        buf[size:end] = chunk  # within the declared size: in place; past it: the array grows
        size = end
    del buf[size:]
    return buf


async def stream_body_to(request: Request, feed: BodyFeed, limit: int, setting: str) -> int:
    """Read the body into ``feed`` as it arrives (413 beyond ``limit``, as ``read_body``); its size.

    The caller calls ``feed.finish()`` after, or ``feed.abort()`` if this raises.
    """
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit:
        raise _too_large(f"the body is {declared} bytes; the limit is {limit} ({setting})", limit)
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise _too_large(f"the body exceeds the limit of {limit} bytes ({setting})", limit)
        await feed.put(chunk)
    return size


def replayed(request: Request, body: bytes) -> Request:
    """A request on the same scope whose body is ``body`` (already read); later receives go to the client."""
    sent = False

    async def receive() -> Message:
        nonlocal sent
        if sent:
            return await request.receive()  # e.g. http.disconnect
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return Request(request.scope, receive)


class JSONBodyRoute(APIRoute):
    """A route whose JSON body FastAPI parses reads it within the app's ``max_json_body_bytes`` first.

    Use it as the ``route_class`` of every router; a route without a body field is unchanged.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        if self.body_field is None:
            return handler
        # FastAPI parses the body before the route's dependencies run: check the API key first here, so
        # a client without one gets its 401 and not a 413 or 422 about a body it may not send (the guard,
        # service/dependencies.py, takes the principal found here from the request's state)
        protected = not is_open(self.path)

        async def bounded(request: Request) -> Response:
            settings = request.app.state.settings
            if protected:
                request.state.principal = check_headers(request.app.state.keys, request.headers)
            body = await read_body(request, settings.max_json_body_bytes, "SYSID_MAX_JSON_BODY_BYTES")
            return await handler(replayed(request, body))

        return bounded
