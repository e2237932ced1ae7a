"""``/healthz`` (process up) and ``/readyz`` (broker reachable, storage writable with free space left).

``/readyz`` names what is not ready but never where the broker is (host, port, credentials): the
exception's text goes to the log.
"""

from __future__ import annotations

import logging

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service import queue as q
from service.dependencies import BaseStorageDep, SettingsDep
from service.diskspace import free_bytes
from service.problems import TYPE_BASE, problem_response
from service.routes.body import JSONBodyRoute
from service.schemas import Health

log = logging.getLogger("sysid.health")
router = APIRouter(tags=["health"], route_class=JSONBodyRoute)


@router.get("/healthz", response_model=Health, summary="The API process is up")
async def healthz() -> dict[str, str]:
    # async: answered on the event loop (a synchronous route is a hand-off to the thread pool)
    return {"status": "ok"}


@router.get("/readyz", response_model=Health, summary="Broker and storage are usable", responses={503: {}})
def readyz(storage: BaseStorageDep, settings: SettingsDep) -> JSONResponse:
    checks: dict[str, str] = {}
    try:
        q.ping(settings)
        checks["broker"] = "ok"
    except Exception as exc:  # any failure means "not ready"
        log.warning("readyz: broker unreachable: %s: %s", type(exc).__name__, exc)
        checks["broker"] = f"unreachable ({type(exc).__name__})"
    try:
        storage.check_writable()
        free = free_bytes(storage.root)
        if free < settings.min_free_bytes:
            checks["storage"] = (
                f"nearly full: {free} bytes free, below the reserve of {settings.min_free_bytes} "
                "(SYSID_MIN_FREE_BYTES)"
            )
        else:
            checks["storage"] = "ok"
    except OSError as exc:
        log.warning("readyz: storage not writable: %s", exc)
        checks["storage"] = f"not writable ({exc.strerror or type(exc).__name__})"
    if all(v == "ok" for v in checks.values()):
        return JSONResponse({"status": "ready", "checks": checks})
    return problem_response(
        503,
        "Service unavailable",
        "; ".join(f"{k}: {v}" for k, v in checks.items()),
        type_=TYPE_BASE + "not-ready",
        headers={"Retry-After": "5"},
        checks=checks,
    )
