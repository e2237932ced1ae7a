"""Response headers on every answer: ``nosniff``, ``no-store``, no ``Server``, ``Location`` from the base URL.

A pure ASGI middleware (it sees streamed answers too). ``Location`` headers are written relative by the
routes (``/v1/jobs/<id>``), never from the request's ``Host``; with ``SYSID_PUBLIC_BASE_URL`` set they are
made absolute on that base. uvicorn adds its own ``server`` header below the app: ``service.run`` and the
Dockerfile start it with ``--no-server-header``.
"""

from __future__ import annotations

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send


class SecurityHeaders:
    """Add ``X-Content-Type-Options: nosniff`` and ``Cache-Control: no-store`` (unless a route set its
    own), drop ``Server``, and put relative ``Location`` headers on ``base_url`` when one is configured."""

    def __init__(self, app: ASGIApp, base_url: str | None = None) -> None:
        self.app = app
        self.base_url = base_url.rstrip("/") if base_url else None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("x-content-type-options", "nosniff")
                headers.setdefault("cache-control", "no-store")
                if "server" in headers:
                    del headers["server"]
                location = headers.get("location")
                if self.base_url and location and location.startswith("/"):
                    headers["location"] = self.base_url + location
            await send(message)

        await self.app(scope, receive, send_with_headers)
