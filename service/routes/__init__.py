"""The API's routers; a new endpoint module = one line in ROUTERS (docs/adding-a-kind.md)."""

from __future__ import annotations

from importlib import import_module

ROUTERS: list[str] = [
    "service.routes.health",
    "service.routes.records",
    "service.routes.jobs",
    "service.routes.events",
    "service.routes.export",
    "service.routes.models",
    "service.routes.kinds",
    "service.routes.signals",
    "service.routes.webhooks",
]


def routers() -> list:
    return [import_module(m).router for m in ROUTERS]
