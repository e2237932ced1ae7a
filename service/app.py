"""The FastAPI application: ``create_app()`` (uvicorn: ``service.app:create_app --factory``)."""

from __future__ import annotations

import inspect
import ipaddress
import logging
from typing import Any

from fastapi import Depends, FastAPI

from service import __version__
from service.auth import is_open
from service.dependencies import guard
from service.diskspace import clean_scratch
from service.headers import SecurityHeaders
from service.metrics import install_metrics
from service.problems import install_problem_handlers, patch_openapi
from service.quotas import RateLimiter
from service.routes import routers
from service.routes.ui import install_pages
from service.schemas import RecordData
from service.settings import Settings, get_settings
from service.storage import Storage
from service.tenants import KeyRing

# FastAPI's own OpenTelemetry (FastAPI >= 0.163) is off: the service exports no traces or OTel metrics
# (its metrics are GET /metrics'), and with it on every request looks up the global providers (~15 us)
NO_NATIVE_TELEMETRY: dict[str, Any] = (
    {"telemetry": {"tracing": False, "metrics": False, "logs": False}}
    if "telemetry" in inspect.signature(FastAPI.__init__).parameters
    else {}
)

DESCRIPTION = """System identification as a service. Upload input/output records (JSON, CSV, MCAP),
submit identification jobs (order sweep, ...), poll their status, fetch result documents and curves.
Errors are RFC 9457 problem details (`application/problem+json`)."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app (routers, problem handlers, OpenAPI patch) configured by ``settings``.

    ``settings`` (default: the process settings from the environment) is the app's only configuration:
    it is kept in ``app.state.settings``, and routes take it as ``SettingsDep`` (data directory, limits,
    broker and queue, test kinds), so two apps in one process with different settings are independent.
    Every ``/v1`` router gets the ``guard`` dependency (service/dependencies.py: the API key, open unless
    ``SYSID_API_KEYS`` is set, then the free-space reserve, the rate and the quotas).
    """
    settings = settings or get_settings()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = FastAPI(
        title="sysid service",
        version=__version__,
        description=DESCRIPTION,
        docs_url=None,  # /docs and /redoc with local assets: service/routes/ui.py
        redoc_url=None,
        **NO_NATIVE_TELEMETRY,
        openapi_tags=[
            {"name": "records", "description": "Input/output records."},
            {"name": "jobs", "description": "Identification jobs, results and curves."},
            {"name": "kinds", "description": "Job kinds and their parameters."},
            {"name": "webhooks", "description": "The tenant's webhook secret."},
            {"name": "health", "description": "Liveness and readiness."},
        ],
    )
    app.state.settings = settings
    app.state.keys = KeyRing(settings.api_keys, settings.api_keys_file, frozenset(settings.admin_tenants))
    refuse_open_exposure(settings, app.state.keys)
    app.state.storage = Storage(settings.data_dir)
    app.state.rate_limiter = RateLimiter(settings.rate_limit_rps, settings.rate_limit_burst)
    clean_scratch(app.state.storage.root, scratch_age_s(settings))
    install_problem_handlers(app)
    app.add_middleware(SecurityHeaders, base_url=settings.public_base_url)
    for r in routers():
        open_routes = [is_open(getattr(route, "path", "")) for route in r.routes]
        if any(open_routes) and not all(open_routes):
            raise RuntimeError(f"router {r.tags} mixes open and protected paths: split it (service/auth.py)")
        if all(open_routes):
            app.include_router(r)
        else:  # protected by default: a new router is not left open by accident
            app.include_router(r, dependencies=[Depends(guard)], responses={401: {}, 429: {}})
    keys = app.state.keys
    if keys.configured:
        logging.getLogger("sysid.service").info(
            "API keys required on /v1 (%d keys, %d tenants)", len(keys), len(keys.tenants())
        )
    install_pages(app)
    install_metrics(app)
    patch_openapi(app, extra_models=(RecordData,))
    return app


def scratch_age_s(settings: Settings) -> float:
    """How old an entry of ``tmp/`` or ``trash/`` must be to be left over (no job can still be writing it)."""
    return max(settings.tmp_max_age_s, settings.job_timeout_s + 120.0)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (``SYSID_HOST``) is a loopback address (or ``localhost``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def refuse_open_exposure(settings: Settings, keys: KeyRing) -> None:
    """Raise unless the API has keys, binds a loopback address, or ``SYSID_ALLOW_OPEN=1`` wants it open."""
    if keys.configured or is_loopback(settings.host) or settings.allow_open:
        return
    raise RuntimeError(
        f"refusing to serve an open API (no SYSID_API_KEYS / SYSID_API_KEYS_FILE) on {settings.host!r}, "
        "which is not a loopback address: configure keys, bind 127.0.0.1, or set SYSID_ALLOW_OPEN=1"
    )
